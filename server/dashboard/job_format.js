// Number, size and duration formats of the job page (one place for each).

/** A number with fixed digits, or a dash when there is none. */
export const number = (value, digits = 3) => (typeof value === "number" ? value.toFixed(digits) : "—");

export const meanStd = (metric, digits = 3) =>
  metric && typeof metric.mean === "number"
    ? `${metric.mean.toFixed(digits)} ± ${(metric.std ?? 0).toFixed(digits)}`
    : "—";

export function formatSize(bytes) {
  if (bytes < 1024) return `${bytes} B`;
  if (bytes < 1024 ** 2) return `${(bytes / 1024).toFixed(1)} KiB`;
  return `${(bytes / 1024 ** 2).toFixed(1)} MiB`;
}

/** 4.2 s, 3 min 05 s, 2 h 07 min. */
export function formatDuration(seconds) {
  if (typeof seconds !== "number" || !Number.isFinite(seconds)) return "";
  if (seconds < 10) return `${seconds.toFixed(1)} s`;
  if (seconds < 60) return `${Math.round(seconds)} s`;
  const minutes = Math.floor(seconds / 60);
  if (minutes < 60) return `${minutes} min ${String(Math.round(seconds % 60)).padStart(2, "0")} s`;
  return `${Math.floor(minutes / 60)} h ${String(minutes % 60).padStart(2, "0")} min`;
}

/** Seconds of policy time per step when the results do not say (their aggregate's
 * step_s; results from before it): TICKS_PER_STEP / TICKS_PER_SECOND. */
export const STEP_SECONDS = 0.02;
/** The bin width when the results do not say (worker/results.py CURVE_BIN_STEPS). */
export const DEFAULT_BIN_STEPS = 10;
