// Formatting shared by the data-collections page's modules (collections.js and
// collection_dataset.js): numbers for people, with the API's own value kept beside them.

import { API, h } from "./common.js";

export const MISSING = "—";

/** A count with thousands separators, as Python's f"{n:,}". */
export function count(n) {
  return Number(n).toLocaleString("en-US");
}

/** Robot hours: two decimals, two significant digits below 0.01 h (a short drill). */
export function hours(value) {
  if (value > 0 && value < 0.01) return value.toPrecision(2);
  return value.toFixed(2);
}

/** A duration for people: "45 s", "12 min 5 s", "3 h 20 min", "2 d 4 h". */
export function duration(seconds) {
  if (seconds === null || seconds === undefined) return MISSING;
  const total = Math.round(seconds);
  if (total < 60) return `${total} s`;
  if (total < 3600) return `${Math.floor(total / 60)} min ${total % 60} s`;
  if (total < 48 * 3600) return `${Math.floor(total / 3600)} h ${Math.floor((total % 3600) / 60)} min`;
  return `${Math.floor(total / 86400)} d ${Math.floor((total % 86400) / 3600)} h`;
}

export function bytes(n) {
  if (n < 1024) return `${n} B`;
  const units = ["KiB", "MiB", "GiB", "TiB"];
  let value = n / 1024;
  let unit = 0;
  while (value >= 1024 && unit < units.length - 1) {
    value /= 1024;
    unit += 1;
  }
  return `${value.toFixed(1)} ${units[unit]}`;
}

export function number(value, decimals) {
  if (typeof value !== "number") return MISSING;
  return decimals === undefined ? count(value) : value.toFixed(decimals);
}

export function valueAttr(value) {
  return value === null || value === undefined ? "" : String(value);
}

export function noiseText(noise) {
  if (!noise) return "none";
  return `${noise.std_nm}:${noise.period_steps} (σ ${noise.std_nm} Nm, resampled every ${noise.period_steps} steps)`;
}

export function collectionPath(name) {
  return `${API}/collections/${encodeURIComponent(name)}`;
}

export function filePath(name, file) {
  return `${collectionPath(name)}/dataset/files/${file.split("/").map(encodeURIComponent).join("/")}`;
}

/** A [dt, dd] pair of a <dl class="facts">; `key` names the dd for tests and styles. */
export function fact(key, term, ...value) {
  return [h("dt", {}, term), h("dd", { dataset: { field: key } }, ...value)];
}

export function numberFact(key, term, value, text, title) {
  return [
    h("dt", title ? { title } : {}, term),
    h("dd", { class: "num-fact", dataset: { field: key, value: valueAttr(value) } }, text),
  ];
}
