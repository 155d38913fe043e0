// qualm::replay release gates (replay/gate.hpp) and the alert comparability of a replay
// (replay/compare.hpp, replay/rescore.hpp): which expressions parse, how a gate is judged
// at, below and above its bound, the JUnit XML a CI reads, and that alerts at thresholds
// made for other K / sigma are not compared. No model, database or DDS: the end-to-end
// run of `qualm replay --gate` is in replay_test.cpp, on its recorded database.
#include "replay/compare.hpp"
#include "replay/gate.hpp"
#include "replay/rescore.hpp"

#include <gtest/gtest.h>
#include <tinyxml2.h>

#include <string>

namespace qualm {
namespace {

using replay::Gate;
using replay::GateOp;

bool contains(const std::string& text, const std::string& part) {
  return text.find(part) != std::string::npos;
}

TEST(ReplayGateParse, TheDocumentedExpression) {
  const auto gates = replay::parse_gates("success>=-0.02,auc>=-0.01,alerts_lost<=2");
  ASSERT_EQ(gates.size(), 3u);
  EXPECT_EQ(gates[0].metric, "success");
  EXPECT_EQ(gates[0].op, GateOp::kAtLeast);
  EXPECT_EQ(gates[0].bound, -0.02);
  EXPECT_EQ(gates[0].text, "success>=-0.02");
  EXPECT_EQ(gates[1].metric, "auc");
  EXPECT_EQ(gates[1].bound, -0.01);
  EXPECT_EQ(gates[2].metric, "alerts_lost");
  EXPECT_EQ(gates[2].op, GateOp::kAtMost);
  EXPECT_EQ(gates[2].bound, 2.0);
}

TEST(ReplayGateParse, SpacesStrictOperatorsAndExponents) {
  const auto gates =
      replay::parse_gates("  auc_early > 1e-3 , alert_agreement<0.5,outcomes_changed<=+3");
  ASSERT_EQ(gates.size(), 3u);
  EXPECT_EQ(gates[0].metric, "auc_early");
  EXPECT_EQ(gates[0].op, GateOp::kAbove);
  EXPECT_EQ(gates[0].bound, 1e-3);
  EXPECT_EQ(gates[0].text, "auc_early > 1e-3");
  EXPECT_EQ(gates[1].op, GateOp::kBelow);
  EXPECT_EQ(gates[1].bound, 0.5);
  EXPECT_EQ(gates[2].op, GateOp::kAtMost);
  EXPECT_EQ(gates[2].bound, 3.0);
  // Every listed metric parses.
  for (const auto& m : replay::gate_metrics()) {
    EXPECT_EQ(replay::parse_gates(m.name + "<=1").at(0).metric, m.name);
  }
}

TEST(ReplayGateParse, MalformedExpressionsSayWhatIsWrong) {
  const std::pair<const char*, const char*> bad[] = {
      {"", "empty gate expression"},
      {"  ", "empty gate expression"},
      {"auc", "has no comparison"},
      {"auc=0.1", "not a comparison"},
      {"auc==0.1", "not a comparison"},
      {"auc=>0", "not a comparison"},
      {"auc!=0", "not a comparison"},
      {"auc>>0", "not a comparison"},
      {">=0.1", "names no metric"},
      {"auc>=", "not a finite number"},
      {"auc>=abc", "not a finite number"},
      {"auc>=0.1x", "not a finite number"},
      {"auc>=0.1 0.2", "not a finite number"},
      {"auc>=nan", "not a finite number"},
      {"auc>=inf", "not a finite number"},
      {"auc>=1e999", "not a finite number"},
      {"auc>=>0", "not a finite number"},
      {"auc>=0,", "empty gate"},
      {",auc>=0", "empty gate"},
      {"auc>=0,,alerts_lost<=1", "empty gate"},
  };
  for (const auto& [expression, message] : bad) {
    try {
      replay::parse_gates(expression);
      ADD_FAILURE() << "parsed '" << expression << "'";
    } catch (const std::invalid_argument& e) {
      EXPECT_TRUE(contains(e.what(), message)) << expression << ": " << e.what();
      EXPECT_TRUE(contains(e.what(), "metrics: success, auc")) << e.what();
    }
  }
}

TEST(ReplayGateParse, AnUnknownMetricNamesEveryKnownOne) {
  try {
    replay::parse_gates("auc>=0,AUC>=0");
    FAIL() << "parsed an unknown metric";
  } catch (const std::invalid_argument& e) {
    EXPECT_TRUE(contains(e.what(), "unknown metric 'AUC'")) << e.what();
    for (const auto& m : replay::gate_metrics())
      EXPECT_TRUE(contains(e.what(), m.name)) << m.name << ": " << e.what();
  }
}

TEST(ReplayGateMode, AMetricTheModeCannotMeasureIsRefused) {
  const auto success = replay::parse_gates("success>=-0.02");
  EXPECT_NO_THROW(replay::check_gates_for_mode(success, "resim"));
  try {
    replay::check_gates_for_mode(success, "offline");
    FAIL() << "success accepted offline";
  } catch (const std::invalid_argument& e) {
    EXPECT_TRUE(contains(e.what(), "the offline mode has no success")) << e.what();
    EXPECT_TRUE(contains(e.what(), "--resim")) << e.what();
  }
  EXPECT_THROW(replay::check_gates_for_mode(success, "open-loop"), std::invalid_argument);
  EXPECT_THROW(replay::check_gates_for_mode(replay::parse_gates("outcomes_changed<=0"), "offline"),
               std::invalid_argument);
  EXPECT_THROW(
      replay::check_gates_for_mode(replay::parse_gates("action_deviation_max<=0.1"), "resim"),
      std::invalid_argument);
  const auto everywhere = replay::parse_gates("auc>=-0.01,alerts_lost<=2,auc_sampling>=0");
  for (const char* mode : {"open-loop", "offline", "resim"})
    EXPECT_NO_THROW(replay::check_gates_for_mode(everywhere, mode)) << mode;
}

// A report summary as report_json() writes it (only the fields the gates read).
nlohmann::json report_with(double auc_baseline, double auc_candidate, int alerts_lost) {
  nlohmann::json summary = {
      {"auc", {{"baseline", auc_baseline}, {"candidate", auc_candidate}}},
      {"auc_early", {{"baseline", 0.5}, {"candidate", nullptr}}},
      {"auc_sampling", {{"baseline", 0.6}, {"candidate", 0.6}}},
      {"success_rate", {{"baseline", 0.77}, {"candidate", 0.75}}},
      {"alerts_lost", alerts_lost},
      {"alerts_gained", 0},
      {"detections_lost", 1},
      {"alert_agreement", 0.9},
      {"alerts_compared", 10},
      {"alerts_not_comparable", {{"episodes", 0}, {"reasons", nlohmann::json::array()}}},
      {"outcomes_changed", 1},
      {"action_deviation", {{"mean", 0.01}, {"max", 0.2}}}};
  return {{"mode", "resim"}, {"summary", summary}};
}

replay::GateResult judge(const std::string& gate, const nlohmann::json& report) {
  const auto results = replay::evaluate_gates(replay::parse_gates(gate), report);
  EXPECT_EQ(results.size(), 1u);
  return results.at(0);
}

TEST(ReplayGateEvaluate, PassFailAndExactlyAtTheBound) {
  const auto report = report_with(0.77, 0.75, 2);
  // 0.75 - 0.77 is -0.020000000000000018 in doubles; the change is rounded to 1e-12, so
  // a change of exactly the bound passes an inclusive gate.
  EXPECT_TRUE(judge("auc>=-0.02", report).passed);
  EXPECT_EQ(*judge("auc>=-0.02", report).value, -0.02);
  EXPECT_FALSE(judge("auc>-0.02", report).passed);
  EXPECT_FALSE(judge("auc>=-0.01", report).passed);
  EXPECT_TRUE(judge("auc>=-0.03", report).passed);
  EXPECT_TRUE(judge("success>=-0.02", report).passed);
  EXPECT_FALSE(judge("success>=-0.019", report).passed);
  EXPECT_TRUE(judge("alerts_lost<=2", report).passed);
  EXPECT_FALSE(judge("alerts_lost<2", report).passed);
  EXPECT_FALSE(judge("alerts_lost<=1", report).passed);
  EXPECT_TRUE(judge("alerts_gained<=0", report).passed);
  EXPECT_FALSE(judge("detections_lost<=0", report).passed);
  EXPECT_TRUE(judge("auc_sampling>=0", report).passed);
  EXPECT_EQ(*judge("auc_sampling>=0", report).value, 0.0);
  EXPECT_TRUE(judge("alert_agreement>=0.9", report).passed);
  EXPECT_TRUE(judge("outcomes_changed<=1", report).passed);
  EXPECT_FALSE(judge("action_deviation_max<0.2", report).passed);
  EXPECT_TRUE(judge("action_deviation_mean<0.02", report).passed);

  const auto fail = judge("alerts_lost<=1", report);
  EXPECT_EQ(fail.message, "alerts_lost = 2, bound <= 1: FAIL");
  EXPECT_EQ(judge("auc>=-0.02", report).message, "auc = -0.02, bound >= -0.02: pass");

  const auto results =
      replay::evaluate_gates(replay::parse_gates("auc>=-0.02,alerts_lost<=1"), report);
  EXPECT_FALSE(replay::all_passed(results));
  const auto j = replay::gates_json("auc>=-0.02,alerts_lost<=1", results);
  EXPECT_EQ(j["passed"], false);
  ASSERT_EQ(j["results"].size(), 2u);
  EXPECT_EQ(j["results"][0]["metric"], "auc");
  EXPECT_EQ(j["results"][0]["op"], ">=");
  EXPECT_EQ(j["results"][0]["bound"], -0.02);
  EXPECT_EQ(j["results"][0]["value"], -0.02);
  EXPECT_EQ(j["results"][0]["passed"], true);
  EXPECT_EQ(j["results"][1]["passed"], false);
  EXPECT_TRUE(
      replay::all_passed(replay::evaluate_gates(replay::parse_gates("auc>=-0.02"), report)));
}

TEST(ReplayGateEvaluate, AGateWithoutAValueFailsAndSaysWhy) {
  auto report = report_with(0.7, 0.7, 0);
  const auto early = judge("auc_early>=-1", report);  // the candidate's AUC is null
  EXPECT_FALSE(early.passed);
  EXPECT_FALSE(early.value);
  EXPECT_TRUE(contains(early.message, "n/a")) << early.message;
  EXPECT_TRUE(contains(early.message, "both outcomes")) << early.message;

  auto& s = report["summary"];
  s["alerts_lost"] = nullptr;
  s["alerts_compared"] = 0;
  s["alerts_not_comparable"] = {
      {"episodes", 10},
      {"reasons", {"perturbation thresholds recorded for m K=5 sigma=0.25 do not fit"}}};
  const auto lost = judge("alerts_lost<=100", report);
  EXPECT_FALSE(lost.passed);
  EXPECT_TRUE(contains(lost.message, "alerts not comparable: perturbation thresholds recorded"))
      << lost.message;
}

TEST(ReplayGateJunit, EscapesAndIsWellFormed) {
  EXPECT_EQ(replay::xml_escape("a<b>&\"c'\x01\td"), "a&lt;b&gt;&amp;&quot;c&apos;?\td");
  auto report = report_with(0.77, 0.75, 3);
  report["summary"]["alerts_lost"] = nullptr;
  report["summary"]["alerts_not_comparable"] = {
      {"episodes", 1}, {"reasons", {"thresholds <recorded> for \"m\" & 'K=5'"}}};
  const auto results =
      replay::evaluate_gates(replay::parse_gates("auc>=-0.02, auc<-0.5,alerts_lost<=2"), report);
  const std::string xml = replay::junit_xml(results);

  tinyxml2::XMLDocument doc;
  ASSERT_EQ(doc.Parse(xml.c_str()), tinyxml2::XML_SUCCESS) << doc.ErrorStr() << "\n" << xml;
  const auto* suites = doc.FirstChildElement("testsuites");
  ASSERT_TRUE(suites);
  const auto* suite = suites->FirstChildElement("testsuite");
  ASSERT_TRUE(suite);
  EXPECT_STREQ(suite->Attribute("name"), "qualm-replay-gate");
  EXPECT_EQ(suite->IntAttribute("tests"), 3);
  EXPECT_EQ(suite->IntAttribute("failures"), 2);
  EXPECT_FALSE(suite->NextSiblingElement("testsuite"));
  std::vector<const tinyxml2::XMLElement*> cases;
  for (auto* c = suite->FirstChildElement("testcase"); c; c = c->NextSiblingElement("testcase"))
    cases.push_back(c);
  ASSERT_EQ(cases.size(), 3u);
  EXPECT_STREQ(cases[0]->Attribute("name"), "auc>=-0.02");
  EXPECT_FALSE(cases[0]->FirstChildElement("failure"));
  EXPECT_STREQ(cases[1]->Attribute("name"), "auc<-0.5");  // '<' escaped and read back
  const auto* f1 = cases[1]->FirstChildElement("failure");
  ASSERT_TRUE(f1);
  EXPECT_STREQ(f1->Attribute("message"), "auc = -0.02, bound < -0.5: FAIL");
  const auto* f2 = cases[2]->FirstChildElement("failure");
  ASSERT_TRUE(f2);
  EXPECT_TRUE(contains(f2->Attribute("message"), "thresholds <recorded> for \"m\" & 'K=5'"))
      << f2->Attribute("message");
}

// A recording made at K = 5, sigma = 0.25 with a perturbation threshold, as a replay
// loads it.
replay::RecordedEpisode recorded_at_k5() {
  replay::RecordedEpisode rec;
  rec.row.episode_id = "robot-1-e0";
  rec.row.outcome = "failure";
  rec.model_id = "m";
  rec.K = 5;
  rec.sigma = 0.25;
  rec.threshold = {0.012, 0.04};
  rec.alerted = {true, false};
  return rec;
}

uq::Calibration calibration_at(int K, double sigma) {
  uq::Calibration c;
  c.model_id = "m";
  c.thresholds.push_back({"perturbation", K, sigma, 5, 0.1, 0.008, 100});
  return c;
}

TEST(ReplayAlertThresholds, OtherKOrSigmaDoNotUseTheRecordedThresholds) {
  const auto rec = recorded_at_k5();
  replay::ThresholdChoice choice;
  // The recorded settings: the recorded delta, comparable.
  auto t = replay::choose_thresholds(choice, rec, "m", 5, 0.25);
  EXPECT_EQ(t[replay::kPerturbation].source, "recorded");
  EXPECT_EQ(t[replay::kPerturbation].delta, 0.012);
  EXPECT_EQ(t[replay::kSampling].delta, 0.04);
  EXPECT_TRUE(t[replay::kPerturbation].note.empty());
  // Other K, other sigma, other model: no threshold, and a note naming both settings.
  for (const auto& [model, K, sigma, candidate] :
       {std::tuple{"m", 2, 0.1, "m K=2 sigma=0.1"}, std::tuple{"m", 5, 0.1, "m K=5 sigma=0.1"},
        std::tuple{"m", 2, 0.25, "m K=2 sigma=0.25"},
        std::tuple{"n", 5, 0.25, "n K=5 sigma=0.25"}}) {
    t = replay::choose_thresholds(choice, rec, model, K, sigma);
    const auto& p = t[replay::kPerturbation];
    EXPECT_EQ(p.source, "") << candidate;
    EXPECT_TRUE(std::isnan(p.delta)) << candidate;
    EXPECT_TRUE(contains(p.note, "recorded for m K=5 sigma=0.25")) << p.note;
    EXPECT_TRUE(contains(p.note, std::string("candidate's ") + candidate)) << p.note;
    replay::CandidateEpisode c;
    c.threshold = t;
    EXPECT_EQ(replay::alerts_not_comparable(rec, c), p.note);
  }
  // sigma does not enter the sampling baseline: its recorded delta still fits at sigma 0.1.
  t = replay::choose_thresholds(choice, rec, "m", 5, 0.1);
  EXPECT_EQ(t[replay::kSampling].source, "recorded");
}

TEST(ReplayAlertThresholds, ACalibrationForTheCandidateReDerivesTheComparison) {
  const auto rec = recorded_at_k5();
  const auto own = calibration_at(2, double(0.1f));
  replay::ThresholdChoice choice;
  choice.model_calibration = &own;
  choice.model_calibration_file = "models/m.calibration.json";
  auto t = replay::choose_thresholds(choice, rec, "m", 2, 0.1f);
  EXPECT_EQ(t[replay::kPerturbation].source, "calibration");
  EXPECT_EQ(t[replay::kPerturbation].delta, 0.008);
  EXPECT_TRUE(contains(t[replay::kPerturbation].note, "models/m.calibration.json"));
  replay::CandidateEpisode c;
  c.threshold = t;
  EXPECT_EQ(replay::alerts_not_comparable(rec, c), "");
  // Not for settings it has no entry for.
  t = replay::choose_thresholds(choice, rec, "m", 3, 0.1f);
  EXPECT_TRUE(std::isnan(t[replay::kPerturbation].delta));
  // --calibration wins over the recorded thresholds, and without an entry means no alerts.
  const auto given = calibration_at(5, 0.1);
  choice.calibration = &given;
  choice.calibration_file = "cal.json";
  t = replay::choose_thresholds(choice, rec, "m", 5, 0.25);
  EXPECT_TRUE(std::isnan(t[replay::kPerturbation].delta));
  EXPECT_TRUE(contains(t[replay::kPerturbation].note, "--calibration cal.json has no"))
      << t[replay::kPerturbation].note;
  // A flag wins over all and is taken as made for the candidate.
  choice.flag[replay::kPerturbation] = 0.5;
  t = replay::choose_thresholds(choice, rec, "m", 2, 0.1);
  EXPECT_EQ(t[replay::kPerturbation].source, "flag");
  c.threshold = t;
  EXPECT_EQ(replay::alerts_not_comparable(rec, c), "");
  // A recording without a threshold never alerted: nothing to compare with.
  auto uncalibrated = rec;
  uncalibrated.threshold = {replay::kNoThreshold, replay::kNoThreshold};
  EXPECT_TRUE(contains(replay::alerts_not_comparable(uncalibrated, c), "recording has no"));
}

// Only comparable episodes count in gained / lost; none comparable is null, not 0.
TEST(ReplayAlertThresholds, TheReportComparesOnlyLikeWithLike) {
  const auto rec = recorded_at_k5();
  replay::EpisodeComparison same, other;
  same.recorded = other.recorded = &rec;
  same.candidate.threshold[replay::kPerturbation] = {"recorded", "", 0.012, ""};
  same.candidate.alerted = {false, false};  // lost
  other.candidate.threshold[replay::kPerturbation] = {"", "", replay::kNoThreshold, "K differs"};
  replay::ReportHeader h;
  h.mode = "offline";
  auto report = replay::report_json(h, {same, other});
  auto& s = report["summary"];
  EXPECT_EQ(s["alerts_compared"], 1);
  EXPECT_EQ(s["alerts_lost"], 1);
  EXPECT_EQ(s["alerts_not_comparable"]["episodes"], 1);
  EXPECT_EQ(s["alerts_not_comparable"]["reasons"], nlohmann::json({"K differs"}));
  EXPECT_EQ(report["episodes"][0]["alert_change"], "lost");
  EXPECT_TRUE(report["episodes"][1]["alert_change"].is_null());
  EXPECT_EQ(report["episodes"][1]["alert_not_comparable"], "K differs");
  EXPECT_TRUE(contains(replay::report_table(report), "K differs"));

  report = replay::report_json(h, {other});
  EXPECT_TRUE(report["summary"]["alerts_lost"].is_null());
  EXPECT_TRUE(report["summary"]["alerts_gained"].is_null());
  EXPECT_TRUE(report["summary"]["alert_agreement"].is_null());
  EXPECT_TRUE(contains(replay::report_table(report), "alerts: not comparable"));
}

}  // namespace
}  // namespace qualm
