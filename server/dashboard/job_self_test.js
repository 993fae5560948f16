// The self-test the robot ran after the job: report.json's self_test
// ({passed, summary, checks: [{name, passed, value, threshold, bound, detail}],
// duration_s, parts}), or null when none ran.

import { fill, h } from "./common.js";
import { number } from "./job_format.js";

const BOUNDS = { max: "≤", min: "≥" };

function checkRow(check) {
  const bound = check.bound ?? check.kind;
  return h(
    "tr",
    { class: check.passed ? "check-passed" : "check-failed", dataset: { check: check.name } },
    h("td", {}, check.name),
    h("td", { class: check.passed ? "passed" : "failed" }, check.passed ? "✓ passed" : "✗ failed"),
    h("td", { class: "num", dataset: { value: String(check.value ?? "") } }, number(check.value, 4)),
    h("td", { class: "num" }, `${BOUNDS[bound] ?? ""} ${number(check.threshold, 3)}`),
    h("td", { class: "muted" }, check.detail || ""),
  );
}

const WAITING = {
  self_test: "the self-test is running (its report comes at the job's end)",
  final: "no self-test ran after this job",
  other: "the self-test runs after the episodes",
};

/** selfTest: report.json's self_test, or null; job: the job (its state says why none). */
export function renderSelfTest(container, selfTest, job) {
  if (!selfTest) {
    const why = job.is_final ? "final" : job.state === "self_test" ? "self_test" : "other";
    fill(container, h("p", { class: "empty" }, WAITING[why]));
    return;
  }
  const checks = selfTest.checks || [];
  const failed = checks.filter((c) => !c.passed).length;
  fill(
    container,
    h(
      "p",
      { class: "self-test-summary", id: "self-test-summary", dataset: { passed: String(Boolean(selfTest.passed)) } },
      h("span", { class: `badge ${selfTest.passed ? "state-succeeded" : "state-failed"}` }, selfTest.passed ? "passed" : "failed"),
      " ",
      selfTest.summary || "",
      h(
        "span",
        { class: "muted" },
        ` · ${checks.length} checks, ${failed} failed` +
          (typeof selfTest.duration_s === "number" ? ` · ${selfTest.duration_s.toFixed(1)} s` : ""),
      ),
    ),
    h(
      "table",
      { id: "self-test-checks", class: "checks" },
      h("thead", {}, h("tr", {}, h("th", {}, "Check"), h("th", {}, "Result"), h("th", {}, "Value"), h("th", {}, "Threshold"), h("th", {}, "Detail"))),
      h("tbody", {}, checks.map(checkRow)),
    ),
  );
}
