// The downloads: every artifact of the job's attempt (videos included), its size and
// its full sha256, as GET {API}/jobs/{id}/artifacts lists them. A download needs the
// token, so a click fetches the file (common.js download) instead of following the link.

import { download, explain, fill, h } from "./common.js";
import { formatSize } from "./job_format.js";

export function renderDownloads(table, artifacts, onError) {
  const tbody = table.querySelector("tbody");
  if (!artifacts.length) {
    fill(tbody, h("tr", {}, h("td", { colspan: 3, class: "empty" }, "no artifacts yet")));
    return;
  }
  fill(
    tbody,
    artifacts.map((artifact) =>
      h(
        "tr",
        { dataset: { artifact: artifact.name } },
        h(
          "td",
          {},
          h(
            "a",
            {
              href: artifact.url,
              class: "download",
              dataset: { name: artifact.name },
              onclick: (event) => {
                event.preventDefault();
                download(artifact.url, artifact.name).catch((e) => onError(explain(e, `Downloading ${artifact.name}`)));
              },
            },
            artifact.name,
          ),
        ),
        h("td", { class: "num", dataset: { bytes: String(artifact.size) } }, formatSize(artifact.size)),
        h("td", {}, h("code", { class: "sha256", dataset: { sha256: artifact.sha256 } }, artifact.sha256)),
      ),
    ),
  );
}
