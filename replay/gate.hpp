// Release gates over a replay report (`qualm replay --gate`): bounds on the summary's
// changes from baseline to candidate, e.g.
//
//   success>=-0.02,auc>=-0.01,alerts_lost<=2
//
// Each gate is `<metric><op><bound>`: op one of >= <= > <, bound a decimal number, gates
// separated by commas (spaces allowed around each part). The metrics are gate_metrics();
// a difference is candidate minus baseline, rounded to 1e-12 so that a change that is
// exactly the bound in decimal (0.75 - 0.77 against -0.02) compares as equal.
//
// Thread-safety: pure functions, reentrant.
#pragma once

#include <nlohmann/json.hpp>

#include <optional>
#include <string>
#include <vector>

namespace qualm::replay {

/// One metric a gate can bound, read from report_json()'s "summary".
struct GateMetric {
  std::string name;
  std::string meaning;             // one line, for usage messages and docs
  bool open_loop, offline, resim;  // the modes whose report has it
};
/// Every metric, in the order usage messages list them.
const std::vector<GateMetric>& gate_metrics();

enum class GateOp { kAtLeast, kAtMost, kAbove, kBelow };  // >= <= > <

struct Gate {
  std::string metric;
  GateOp op = GateOp::kAtLeast;
  double bound = 0;
  std::string text;  // as written, trimmed: "auc>=-0.01"
};

/// Parses a gate expression. Throws std::invalid_argument naming the bad part and, for an
/// unknown metric, every known one.
std::vector<Gate> parse_gates(const std::string& expression);

/// Throws std::invalid_argument naming the first gate whose metric a report of `mode`
/// ("open-loop" | "offline" | "resim") does not have, and the modes that have it.
void check_gates_for_mode(const std::vector<Gate>& gates, const std::string& mode);

struct GateResult {
  Gate gate;
  std::optional<double> value;  // empty: the report has no value (then the gate fails)
  bool passed = false;
  std::string message;  // "auc = -0.0312, bound >= -0.01: FAIL" or why there is no value
};

/// The value of `metric` in `report`, or empty with `why` set (AUC without both
/// outcomes, alerts not comparable).
std::optional<double> gate_value(const nlohmann::json& report, const std::string& metric,
                                 std::string* why = nullptr);

/// Each gate against `report`. A gate without a value fails: a release is not let
/// through on evidence the replay could not produce.
std::vector<GateResult> evaluate_gates(const std::vector<Gate>& gates,
                                       const nlohmann::json& report);
inline bool all_passed(const std::vector<GateResult>& results) {
  for (const auto& r : results)
    if (!r.passed) return false;
  return true;
}

/// The report's "gate" object: expression, passed, and one result per gate (metric, op,
/// bound, value, passed, message).
nlohmann::json gates_json(const std::string& expression, const std::vector<GateResult>& results);

/// JUnit XML: one <testsuite name="qualm-replay-gate">, one <testcase> per gate (named
/// by the gate's text), a <failure message="..."> for a failed one.
std::string junit_xml(const std::vector<GateResult>& results);

/// `text` with & < > " ' escaped and characters XML 1.0 cannot hold (controls other than
/// tab, newline, carriage return) replaced by '?'.
std::string xml_escape(const std::string& text);

}  // namespace qualm::replay
