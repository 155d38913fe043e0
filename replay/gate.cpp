#include "replay/gate.hpp"

#include <cerrno>
#include <cmath>
#include <cstdio>
#include <cstdlib>
#include <stdexcept>

namespace qualm::replay {
namespace {

std::string trim(const std::string& s) {
  const auto b = s.find_first_not_of(" \t");
  if (b == std::string::npos) return "";
  const auto e = s.find_last_not_of(" \t");
  return s.substr(b, e - b + 1);
}

const GateMetric* find_metric(const std::string& name) {
  for (const auto& m : gate_metrics())
    if (m.name == name) return &m;
  return nullptr;
}

std::string known_metrics() {
  std::string out;
  for (const auto& m : gate_metrics()) out += (out.empty() ? "" : ", ") + m.name;
  return out;
}

const char* op_text(GateOp op) {
  switch (op) {
    case GateOp::kAtLeast:
      return ">=";
    case GateOp::kAtMost:
      return "<=";
    case GateOp::kAbove:
      return ">";
    case GateOp::kBelow:
      return "<";
  }
  return "?";
}

std::string fmt_value(double v) {
  char buf[32];
  std::snprintf(buf, sizeof buf, "%.6g", v);
  return buf;
}

// Candidate minus baseline of summary[key], rounded to 1e-12 (see gate.hpp).
std::optional<double> change(const nlohmann::json& summary, const std::string& key,
                             const std::string& what, std::string* why) {
  const auto& pair = summary.value(key, nlohmann::json::object());
  const auto b = pair.value("baseline", nlohmann::json());
  const auto c = pair.value("candidate", nlohmann::json());
  if (!b.is_number() || !c.is_number()) {
    if (why) {
      const char* side = b.is_number() ? "candidate" : c.is_number() ? "baseline" : "two sides";
      *why = what + " is not available for the " + side;
      if (key.rfind("auc", 0) == 0) *why += " (an AUC needs episodes of both outcomes)";
    }
    return std::nullopt;
  }
  return std::round((c.get<double>() - b.get<double>()) * 1e12) / 1e12;
}

}  // namespace

const std::vector<GateMetric>& gate_metrics() {
  static const std::vector<GateMetric> all = {
      {"success", "change in success rate (resim: candidate outcomes against the recorded ones)",
       false, false, true},
      {"auc", "change in failure-detection AUC of the perturbation episode score", true, true,
       true},
      {"auc_early", "change in AUC of the early-cut perturbation score", true, true, true},
      {"auc_sampling", "change in AUC of the sampling-baseline episode score", true, true, true},
      {"auc_consistency", "change in AUC of the consistency episode score", true, true, true},
      {"auc_fused", "change in AUC of the fused episode score", true, true, true},
      {"alerts_lost", "episodes that alerted in the baseline but not in the candidate", true, true,
       true},
      {"detections_lost",
       "failed episodes (on both sides) that alerted in the baseline but not in the candidate",
       true, true, true},
      {"alerts_gained", "episodes that alerted in the candidate but not in the baseline", true,
       true, true},
      {"alert_agreement", "fraction of compared episodes whose alert is unchanged (0..1)", true,
       true, true},
      {"outcomes_changed", "episodes whose re-simulated outcome differs from the recorded one",
       false, false, true},
      {"action_deviation_mean", "mean |new - recorded| over the nominal chunks' elements", true,
       true, false},
      {"action_deviation_max", "largest |new - recorded| of a nominal chunk element", true, true,
       false},
  };
  return all;
}

std::vector<Gate> parse_gates(const std::string& expression) {
  const std::string usage =
      " (a gate is <metric><op><bound>, op one of >= <= > <, gates separated by commas; "
      "metrics: " +
      known_metrics() + ")";
  std::vector<Gate> gates;
  if (trim(expression).empty()) throw std::invalid_argument("empty gate expression" + usage);
  std::size_t from = 0;
  while (true) {
    const auto comma = expression.find(',', from);
    const std::string part = trim(
        expression.substr(from, comma == std::string::npos ? std::string::npos : comma - from));
    if (part.empty()) {
      throw std::invalid_argument("empty gate in '" + expression + "'" + usage);
    }
    const auto at = part.find_first_of("<>=!");
    if (at == std::string::npos) {
      throw std::invalid_argument("gate '" + part + "' has no comparison" + usage);
    }
    Gate g;
    g.text = part;
    g.metric = trim(part.substr(0, at));
    std::size_t len = 1;
    if (part.compare(at, 2, ">=") == 0) {
      g.op = GateOp::kAtLeast, len = 2;
    } else if (part.compare(at, 2, "<=") == 0) {
      g.op = GateOp::kAtMost, len = 2;
    } else if (part[at] == '>' && part.compare(at, 2, ">>") != 0) {
      g.op = GateOp::kAbove;
    } else if (part[at] == '<' && part.compare(at, 2, "<<") != 0) {
      g.op = GateOp::kBelow;
    } else {
      throw std::invalid_argument("gate '" + part + "': '" + part.substr(at, 2) +
                                  "' is not a comparison" + usage);
    }
    if (g.metric.empty())
      throw std::invalid_argument("gate '" + part + "' names no metric" + usage);
    if (!find_metric(g.metric)) {
      throw std::invalid_argument("gate '" + part + "': unknown metric '" + g.metric + "'" + usage);
    }
    const std::string bound = trim(part.substr(at + len));
    char* end = nullptr;
    errno = 0;
    g.bound = bound.empty() ? 0 : std::strtod(bound.c_str(), &end);
    if (bound.empty() || end != bound.c_str() + bound.size() || errno == ERANGE ||
        !std::isfinite(g.bound)) {
      throw std::invalid_argument("gate '" + part + "': bound '" + bound +
                                  "' is not a finite number" + usage);
    }
    gates.push_back(std::move(g));
    if (comma == std::string::npos) break;
    from = comma + 1;
  }
  return gates;
}

void check_gates_for_mode(const std::vector<Gate>& gates, const std::string& mode) {
  for (const auto& g : gates) {
    const GateMetric& m = *find_metric(g.metric);
    const bool has = mode == "resim" ? m.resim : mode == "offline" ? m.offline : m.open_loop;
    if (has) continue;
    std::string modes;
    if (m.open_loop) modes += "open loop (--compare)";
    if (m.offline) modes += std::string(modes.empty() ? "" : ", ") + "--offline";
    if (m.resim) modes += std::string(modes.empty() ? "" : ", ") + "--resim";
    throw std::invalid_argument("gate '" + g.text + "': the " + mode + " mode has no " + g.metric +
                                " (" + m.meaning + "); it is measured by " + modes);
  }
}

std::optional<double> gate_value(const nlohmann::json& report, const std::string& metric,
                                 std::string* why) {
  const auto& s = report.at("summary");
  if (metric == "success") return change(s, "success_rate", "the success rate", why);
  if (metric == "auc" || metric == "auc_early" || metric == "auc_sampling" ||
      metric == "auc_consistency" || metric == "auc_fused") {
    return change(s, metric, metric, why);
  }
  auto count = [&](const std::string& key, const std::string& what) -> std::optional<double> {
    const auto v = s.value(key, nlohmann::json());
    if (v.is_number()) return v.get<double>();
    if (why) {
      const auto nc = s.value("alerts_not_comparable", nlohmann::json::object());
      if (key != "outcomes_changed" && nc.contains("reasons") && !nc["reasons"].empty()) {
        *why = "alerts not comparable: " + nc["reasons"][0].get<std::string>();
      } else {
        *why = what + " is not in the report";
      }
    }
    return std::nullopt;
  };
  if (metric == "alerts_lost" || metric == "detections_lost" || metric == "alerts_gained" ||
      metric == "alert_agreement" || metric == "outcomes_changed") {
    return count(metric, metric);
  }
  if (metric == "action_deviation_mean" || metric == "action_deviation_max") {
    const auto v = s.value("action_deviation", nlohmann::json::object())
                       .value(metric == "action_deviation_mean" ? "mean" : "max", nlohmann::json());
    if (v.is_number()) return v.get<double>();
    if (why) *why = metric + " is not available (no step was compared)";
    return std::nullopt;
  }
  throw std::invalid_argument("unknown gate metric '" + metric + "' (metrics: " + known_metrics() +
                              ")");
}

std::vector<GateResult> evaluate_gates(const std::vector<Gate>& gates,
                                       const nlohmann::json& report) {
  std::vector<GateResult> out;
  for (const auto& g : gates) {
    GateResult r;
    r.gate = g;
    std::string why;
    r.value = gate_value(report, g.metric, &why);
    const std::string bound = std::string(op_text(g.op)) + " " + fmt_value(g.bound);
    if (!r.value) {
      r.passed = false;
      r.message = g.metric + " = n/a, bound " + bound + ": FAIL (" + why + ")";
    } else {
      const double v = *r.value;
      switch (g.op) {
        case GateOp::kAtLeast:
          r.passed = v >= g.bound;
          break;
        case GateOp::kAtMost:
          r.passed = v <= g.bound;
          break;
        case GateOp::kAbove:
          r.passed = v > g.bound;
          break;
        case GateOp::kBelow:
          r.passed = v < g.bound;
          break;
      }
      r.message = g.metric + " = " + fmt_value(v) + ", bound " + bound + ": " +
                  (r.passed ? "pass" : "FAIL");
    }
    out.push_back(std::move(r));
  }
  return out;
}

nlohmann::json gates_json(const std::string& expression, const std::vector<GateResult>& results) {
  nlohmann::json list = nlohmann::json::array();
  for (const auto& r : results) {
    list.push_back({{"gate", r.gate.text},
                    {"metric", r.gate.metric},
                    {"op", op_text(r.gate.op)},
                    {"bound", r.gate.bound},
                    {"value", r.value ? nlohmann::json(*r.value) : nlohmann::json()},
                    {"passed", r.passed},
                    {"message", r.message}});
  }
  return {{"expression", expression}, {"passed", all_passed(results)}, {"results", list}};
}

std::string xml_escape(const std::string& text) {
  std::string out;
  out.reserve(text.size());
  for (const char ch : text) {
    const auto u = static_cast<unsigned char>(ch);
    switch (ch) {
      case '&':
        out += "&amp;";
        break;
      case '<':
        out += "&lt;";
        break;
      case '>':
        out += "&gt;";
        break;
      case '"':
        out += "&quot;";
        break;
      case '\'':
        out += "&apos;";
        break;
      default:
        out += (u < 0x20 && ch != '\t' && ch != '\n' && ch != '\r') || u == 0x7f ? '?' : ch;
    }
  }
  return out;
}

std::string junit_xml(const std::vector<GateResult>& results) {
  int failures = 0;
  for (const auto& r : results) failures += !r.passed;
  std::string out = "<?xml version=\"1.0\" encoding=\"UTF-8\"?>\n";
  out += "<testsuites name=\"qualm-replay\" tests=\"" + std::to_string(results.size()) +
         "\" failures=\"" + std::to_string(failures) + "\">\n";
  out += "  <testsuite name=\"qualm-replay-gate\" tests=\"" + std::to_string(results.size()) +
         "\" failures=\"" + std::to_string(failures) + "\" errors=\"0\" skipped=\"0\">\n";
  for (const auto& r : results) {
    out += "    <testcase classname=\"qualm-replay-gate\" name=\"" + xml_escape(r.gate.text) + "\"";
    if (r.passed) {
      out += ">\n      <system-out>" + xml_escape(r.message) + "</system-out>\n    </testcase>\n";
    } else {
      out += ">\n      <failure message=\"" + xml_escape(r.message) + "\" type=\"gate\">" +
             xml_escape(r.message) + "</failure>\n    </testcase>\n";
    }
  }
  out += "  </testsuite>\n</testsuites>\n";
  return out;
}

}  // namespace qualm::replay
