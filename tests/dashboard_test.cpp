// Tests of the fleet dashboard: the HTTP server on an ephemeral port over a generated
// episode database (filters, pagination, errors, static files and their safety, headers)
// and live updates: a FailureAlert published on DDS reaches an SSE client, a malformed
// sample does not. The connection front against hostile clients: header deadlines, SSE
// refused at once, Host checks, percent-encoding, 414; and the database read by a user
// who cannot write it. DDS tests use their own domain ids.
#include "services/common/dds.hpp"
#include "services/dashboard/api.hpp"
#include "services/dashboard/fixture.hpp"
#include "services/dashboard/front.hpp"
#include "services/dashboard/server.hpp"
#include "storage/database.hpp"
#include "storage/writer.hpp"

#include <gtest/gtest.h>
#include <httplib.h>
#include <nlohmann/json.hpp>

#include <arpa/inet.h>
#include <netinet/in.h>
#include <poll.h>
#include <pwd.h>
#include <sys/socket.h>
#include <sys/wait.h>
#include <unistd.h>

#include <algorithm>
#include <atomic>
#include <chrono>
#include <cmath>
#include <filesystem>
#include <fstream>
#include <mutex>
#include <set>
#include <thread>

namespace qualm::dashboard {
namespace {

using nlohmann::json;
using namespace std::chrono_literals;

constexpr int kRobots = 3, kEpisodes = 30;

// One database for the whole suite (writing it takes about a second).
class DashboardEnv : public ::testing::Environment {
 public:
  void SetUp() override {
    if (std::getenv(kReadOnlyChildDb)) return;  // the read-only check's child needs none
    dir =
        std::filesystem::temp_directory_path() / ("qualm-dashboard-" + std::to_string(::getpid()));
    std::filesystem::remove_all(dir);
    std::filesystem::create_directories(dir);
    db = (dir / "episodes.db").string();
    FixtureOptions o;
    o.robots = kRobots;
    o.episodes = kEpisodes;
    o.running = 1;
    o.seed = 5;
    const auto s = write_fixture(db, o);
    ASSERT_TRUE(s.ok()) << s.message();
  }
  void TearDown() override {
    std::error_code ec;
    if (!dir.empty()) std::filesystem::remove_all(dir, ec);
  }
  // Set in the child that ReadOnlyWal runs as another user: the database to check.
  static constexpr const char* kReadOnlyChildDb = "QUALM_TEST_READONLY_DB";
  static inline std::filesystem::path dir;
  static inline std::string db;
};

const auto* const env = ::testing::AddGlobalTestEnvironment(new DashboardEnv);

// A server over the suite's database on an ephemeral port, stopped when the test ends.
class DashboardTest : public ::testing::Test {
 protected:
  void SetUp() override { start({}); }
  void start(DashboardConfig c) {
    server_.reset();
    c.db_path = c.db_path.empty() ? DashboardEnv::db : c.db_path;
    c.port = 0;
    c.live = c.live && c.domain.has_value();
    c.heartbeat = 200ms;
    server_ = std::make_unique<DashboardServer>(c);
    server_->start();
    client_ = std::make_unique<httplib::Client>("127.0.0.1", server_->port());
    client_->set_read_timeout(10, 0);
  }
  json get_json(const std::string& path, int expected_status = 200) {
    auto res = client_->Get(path.c_str());
    EXPECT_TRUE(res) << path;
    if (!res) return {};
    EXPECT_EQ(res->status, expected_status) << path << ": " << res->body;
    EXPECT_EQ(res->get_header_value("Content-Type"), "application/json; charset=utf-8") << path;
    return json::parse(res->body);
  }
  void expect_error(const std::string& path, int status, const std::string& words) {
    const json j = get_json(path, status);
    ASSERT_TRUE(j.contains("error")) << path;
    EXPECT_NE(j["error"].get<std::string>().find(words), std::string::npos)
        << path << ": " << j["error"];
  }
  std::unique_ptr<DashboardServer> server_;
  std::unique_ptr<httplib::Client> client_;
};

TEST_F(DashboardTest, StatusReportsTheDatabase) {
  const json j = get_json("/api/status");
  EXPECT_TRUE(j["database"]["ok"].get<bool>());
  EXPECT_EQ(j["database"]["stats"]["episodes"], kEpisodes);
  EXPECT_EQ(j["database"]["stats"]["robots"], kRobots);
  EXPECT_FALSE(j["live"]["enabled"].get<bool>());
}

TEST_F(DashboardTest, EpisodeListIsPaginatedAndCountsTheTotal) {
  const json page1 = get_json("/api/episodes?limit=7&sort=episode_id&order=asc");
  EXPECT_EQ(page1["total"], kEpisodes);
  ASSERT_EQ(page1["episodes"].size(), 7u);
  const json page2 = get_json("/api/episodes?limit=7&offset=7&sort=episode_id&order=asc");
  ASSERT_EQ(page2["episodes"].size(), 7u);
  EXPECT_LT(page1["episodes"][6]["episode_id"].get<std::string>(),
            page2["episodes"][0]["episode_id"].get<std::string>());
  const json last = get_json("/api/episodes?limit=7&offset=28");
  EXPECT_EQ(last["episodes"].size(), 2u);
  const json beyond = get_json("/api/episodes?offset=1000");
  EXPECT_EQ(beyond["episodes"].size(), 0u);
  EXPECT_EQ(beyond["total"], kEpisodes);
}

TEST_F(DashboardTest, EpisodeListSortsByScore) {
  const json j = get_json("/api/episodes?sort=score_perturbation&order=desc&limit=500");
  double previous = 1e9;
  for (const auto& e : j["episodes"]) {
    const double s = e["score_perturbation"];
    EXPECT_LE(s, previous);
    previous = s;
  }
}

TEST_F(DashboardTest, EpisodeFiltersSelectMatchingEpisodes) {
  const json robot = get_json("/api/episodes?robot=robot-2&limit=500");
  EXPECT_EQ(robot["total"], kEpisodes / kRobots);
  for (const auto& e : robot["episodes"]) EXPECT_EQ(e["robot_id"], "robot-2");

  const json failed = get_json("/api/episodes?outcome=failure&alerted=true&limit=500");
  EXPECT_GT(failed["total"].get<int>(), 0);
  for (const auto& e : failed["episodes"]) {
    EXPECT_EQ(e["outcome"], "failure");
    EXPECT_TRUE(e["alerted"].get<bool>());
  }
  const json scored = get_json("/api/episodes?min_score=0.01&max_score=0.03&limit=500");
  for (const auto& e : scored["episodes"]) {
    EXPECT_GE(e["score_perturbation"].get<double>(), 0.01);
    EXPECT_LE(e["score_perturbation"].get<double>(), 0.03);
  }
  // The score range applies to any of the four methods' episode score.
  const json fused = get_json("/api/episodes?score_method=fused&min_score=2.31&limit=500");
  EXPECT_GT(fused["total"].get<int>(), 0);
  for (const auto& e : fused["episodes"]) EXPECT_GE(e["score_fused"].get<double>(), 2.31);
  expect_error("/api/episodes?score_method=magic", 400,
               "perturbation, sampling, consistency or fused");
  const json by_fused = get_json("/api/episodes?sort=score_fused&order=desc&limit=500");
  for (std::size_t i = 1; i < by_fused["episodes"].size(); ++i) {
    EXPECT_GE(by_fused["episodes"][i - 1]["score_fused"].get<double>(),
              by_fused["episodes"][i]["score_fused"].get<double>());
  }
  const json all = get_json("/api/episodes?limit=500");
  const std::string suite = all["episodes"][0]["suite"];
  const json by_suite = get_json("/api/episodes?limit=500&suite=" + suite);
  EXPECT_GT(by_suite["total"].get<int>(), 0);
  for (const auto& e : by_suite["episodes"]) EXPECT_EQ(e["suite"], suite);
  const std::uint64_t t = all["episodes"][5]["started_ns"];
  const json since = get_json("/api/episodes?limit=500&since=" + std::to_string(t));
  EXPECT_EQ(since["total"], 6);  // newest first: the five before it and itself
  const json empty = get_json("/api/episodes?robot=nobody");
  EXPECT_EQ(empty["total"], 0);
  // A blank form field means "any".
  EXPECT_EQ(get_json("/api/episodes?robot=&suite=")["total"], kEpisodes);
}

TEST_F(DashboardTest, BadParametersAre400WithAMessage) {
  expect_error("/api/episodes?limit=0", 400, "limit");
  expect_error("/api/episodes?limit=abc", 400, "limit");
  expect_error("/api/episodes?offset=-1", 400, "offset");
  expect_error("/api/episodes?sort=robot_id;DROP%20TABLE%20episodes", 400, "cannot sort");
  expect_error("/api/episodes?order=sideways", 400, "order");
  expect_error("/api/episodes?outcome=maybe", 400, "outcome");
  expect_error("/api/episodes?min_score=nan", 400, "min_score");
  expect_error("/api/episodes?min_score=0.5&max_score=0.1", 400, "greater");
  expect_error("/api/episodes?alerted=perhaps", 400, "alerted");
  expect_error("/api/episodes?task=1x", 400, "task");
  expect_error("/api/episodes?colour=red", 400, "unknown parameter 'colour'");
  expect_error("/api/episodes?limit=5&limit=6", 400, "more than once");
  expect_error("/api/alerts?method=magic", 400, "method");
  expect_error("/api/episodes/robot-1-001000/frames/x/agentview", 400, "step");
  expect_error("/api/episodes/robot-1-001000/frames/0/..", 400, "camera");
  expect_error("/api/events?topics=everything", 400, "topics");
  // The table is still there after the attempted injection.
  EXPECT_EQ(get_json("/api/episodes")["total"], kEpisodes);
}

TEST_F(DashboardTest, UnknownIdsAre404) {
  expect_error("/api/episodes/no-such-episode", 404, "no episode");
  expect_error("/api/episodes/robot-1-001000/frames/1/agentview", 404, "no frame");
  expect_error("/api/episodes/robot-1-001000/frames/0/thermal", 404, "no frame");
  expect_error("/api/eval-runs/nope", 404, "no eval run");
  expect_error("/api/replay-reports/nope", 404, "no replay report");
  expect_error("/api/no-such-endpoint", 404, "no API endpoint");
}

TEST_F(DashboardTest, EpisodeDetailHasStepsOfBothMethodsAndFrameUrls) {
  const json list = get_json("/api/episodes?alerted=true&limit=1");
  ASSERT_EQ(list["episodes"].size(), 1u);
  const std::string id = list["episodes"][0]["episode_id"];
  const json d = get_json("/api/episodes/" + id);
  EXPECT_EQ(d["episode"]["episode_id"], id);
  ASSERT_FALSE(d["steps"].empty());
  const json& s = d["steps"][0];
  for (const char* m : {"perturbation", "sampling"}) {
    ASSERT_TRUE(s[m].is_object()) << m;
    for (const char* k : {"u", "U", "max", "threshold"}) EXPECT_TRUE(s[m][k].is_number()) << m << k;
  }
  EXPECT_EQ(s["nominal"].size(), std::size_t(s["horizon"].get<int>() * s["action_dim"].get<int>()));
  ASSERT_FALSE(d["alerts"].empty());
  EXPECT_EQ(d["alerts"][0]["step"], d["episode"]["first_alert_step"]);
  EXPECT_EQ(d["frames"]["cameras"], json({"agentview", "wrist"}));
  ASSERT_FALSE(d["frames"]["steps"].empty());
  std::string url = d["frames"]["url"];
  url.replace(url.find("{step}"), 6, std::to_string(d["frames"]["steps"][0].get<int>()));
  url.replace(url.find("{camera}"), 8, "wrist");
  auto png = client_->Get(url.c_str());
  ASSERT_TRUE(png);
  EXPECT_EQ(png->status, 200);
  EXPECT_EQ(png->get_header_value("Content-Type"), "image/png");
  EXPECT_EQ(png->body.substr(1, 3), "PNG");
  EXPECT_NE(png->get_header_value("Cache-Control").find("max-age"), std::string::npos);
}

// The consistency and fused detectors beside the paper's two (storage schema 4): per step
// in the shape of the others, null where a method did not score the step; per episode
// their full and early scores.
TEST_F(DashboardTest, EpisodeDetailHasTheConsistencyAndFusedScores) {
  const json list = get_json("/api/episodes?outcome=failure&alerted=true&limit=1");
  ASSERT_EQ(list["episodes"].size(), 1u);
  const json& row = list["episodes"][0];
  for (const char* key : {"score_consistency", "early_consistency", "score_fused", "early_fused"})
    EXPECT_TRUE(row[key].is_number()) << key;
  const json d = get_json("/api/episodes/" + row["episode_id"].get<std::string>());
  EXPECT_EQ(d["episode"]["score_fused"], row["score_fused"]);
  const json& steps = d["steps"];
  ASSERT_GT(steps.size(), 2u);
  // Consistency needs the previous chunk: none at the first query, which keeps its keys.
  EXPECT_TRUE(steps[0].contains("consistency"));
  EXPECT_TRUE(steps[0]["consistency"].is_null());
  EXPECT_TRUE(steps[0]["perturbation"].is_object());
  double max_fused = 0, max_consistency = 0;
  for (std::size_t i = 1; i < steps.size(); ++i) {
    for (const char* m : {"consistency", "fused"}) {
      ASSERT_TRUE(steps[i][m].is_object()) << m << " at " << steps[i]["step"];
      for (const char* k : {"u", "U", "max", "threshold"})
        EXPECT_TRUE(steps[i][m][k].is_number()) << m << k;
      EXPECT_TRUE(steps[i][m]["alert"].is_boolean());
    }
    EXPECT_DOUBLE_EQ(steps[i]["consistency"]["threshold"].get<double>(), 0.015);
    // Fused is a -ln p: it alerts above -ln(alpha), and its u, U and max are the same f.
    EXPECT_NEAR(steps[i]["fused"]["threshold"].get<double>(), 2.302585, 1e-6);
    EXPECT_EQ(steps[i]["fused"]["U"], steps[i]["fused"]["u"]);
    max_fused = std::max(max_fused, steps[i]["fused"]["U"].get<double>());
    max_consistency = std::max(max_consistency, steps[i]["consistency"]["U"].get<double>());
  }
  EXPECT_DOUBLE_EQ(d["episode"]["score_fused"].get<double>(), max_fused);
  EXPECT_DOUBLE_EQ(d["episode"]["score_consistency"].get<double>(), max_consistency);
  // This failure's fused score crossed its threshold, and the alert names the method.
  EXPECT_TRUE(steps.back()["fused"]["alert"].get<bool>());
  bool fused_alert = false;
  for (const auto& a : d["alerts"]) fused_alert = fused_alert || a["method"] == "fused";
  EXPECT_TRUE(fused_alert);
}

// Rows written without the newer methods (valid 0 and NULL scores, as a database migrated
// from schema 3 holds them) read as null, not as zeros or an error.
TEST_F(DashboardTest, StepsNotScoredByTheNewerMethodsReadAsNull) {
  const std::string db = (DashboardEnv::dir / "older.db").string();
  {
    auto w = storage::EpisodeWriter::open(db, {});
    ASSERT_TRUE(w.ok()) << w.status().message();
    w.value()->put(storage::EpisodeStartRecord{"old-1", "robot-o", "goal", "", 0, 7, "open it", 300,
                                               "m", 1'797'212'150'000'000'000ull});
    for (int q = 0; q < 3; ++q) {
      storage::StepRecord s;
      s.episode_id = "old-1";
      s.robot_id = "robot-o";
      s.step = 4 * q;
      s.query = q;
      s.stamp_ns = 1'797'212'150'000'000'000ull + std::uint64_t(q);
      s.perturbation = {.chunk = 0.004, .window = 0.004, .running_max = 0.004, .threshold = 0.01};
      s.sampling = {.chunk = 0.006, .window = 0.006, .running_max = 0.006, .threshold = 0.02};
      w.value()->put(s);  // consistency and fused: valid = false
    }
    w.value()->put(storage::EpisodeEndRecord{"old-1", "robot-o", "success", 12, "",
                                             1'797'212'151'000'000'000ull});
    ASSERT_TRUE(w.value()->flush().ok());
  }
  DashboardConfig c;
  c.db_path = db;
  start(c);
  const json d = get_json("/api/episodes/old-1");
  ASSERT_EQ(d["steps"].size(), 3u);
  for (const auto& s : d["steps"]) {
    EXPECT_TRUE(s["perturbation"].is_object());
    EXPECT_TRUE(s["consistency"].is_null());
    EXPECT_TRUE(s["fused"].is_null());
  }
  for (const char* key : {"score_consistency", "early_consistency", "score_fused", "early_fused"})
    EXPECT_TRUE(d["episode"][key].is_null()) << key;
  const json list = get_json("/api/episodes");
  ASSERT_EQ(list["episodes"].size(), 1u);
  EXPECT_TRUE(list["episodes"][0]["score_fused"].is_null());
  const json robots = get_json("/api/robots");
  ASSERT_EQ(robots["robots"].size(), 1u);
  const json& point = robots["robots"][0]["latest_history"][0];
  ASSERT_EQ(point.size(), 9u);
  for (int i = 5; i < 9; ++i) EXPECT_TRUE(point[i].is_null()) << i;
  // A method scored at no step of the recent episodes has no threshold row.
  for (const auto& t : get_json("/api/thresholds")["recorded"])
    EXPECT_TRUE(t["method"] == "perturbation" || t["method"] == "sampling") << t["method"];
}

TEST_F(DashboardTest, EvalRunsPassTheNewerDetectorsThrough) {
  const json run = get_json("/api/eval-runs/fixture-eval-1");
  const json& r = run["results"];
  EXPECT_EQ(r["fusion"], "bonferroni");
  ASSERT_FALSE(r["table1"].empty());
  for (const auto& row : r["table1"]) {
    for (const char* m : {"consistency", "fused"}) {
      for (const char* k : {"auc_full", "auc_early"}) EXPECT_TRUE(row[m][k].is_number()) << m;
      EXPECT_EQ(row[m]["ci_full"].size(), 2u) << m;
    }
    for (const char* k : {"diff_full", "p_full", "diff_early", "p_early"})
      EXPECT_TRUE(row["paired_fused"][k].is_number()) << k;
    EXPECT_TRUE(row["fused_versus"] == "perturbation" || row["fused_versus"] == "sampling");
  }
  for (const auto& row : r["table2"]) EXPECT_TRUE(row["fused_auc"].is_number()) << row["K"];
  for (const auto& row : r["sigma_sweep"]) EXPECT_TRUE(row["fused_auc"].is_number());
  std::set<std::string> conformal;
  for (const auto& c : r["conformal"]) conformal.insert(c["method"]);
  EXPECT_EQ(conformal, (std::set<std::string>{"perturbation", "sampling", "consistency", "fused"}));
  for (const auto& [suite, curves] : r["roc"].items()) {
    EXPECT_EQ(curves.size(), 4u) << suite;
    EXPECT_TRUE(curves["fused"].is_array()) << suite;
  }
  // The older run predates them: none of their keys, as a real older run.
  const json old = get_json("/api/eval-runs/fixture-eval-0")["results"];
  EXPECT_FALSE(old.contains("fusion"));
  for (const auto& row : old["table1"]) {
    for (const char* k : {"consistency", "fused", "paired_fused", "fused_versus"})
      EXPECT_FALSE(row.contains(k)) << k;
  }
  for (const auto& row : old["table2"]) EXPECT_FALSE(row.contains("fused_auc"));
}

TEST_F(DashboardTest, AlertsRobotsFacetsEvalAndReplay) {
  const json alerts = get_json("/api/alerts?limit=5");
  EXPECT_GT(alerts["total"].get<int>(), 0);
  EXPECT_LE(alerts["alerts"].size(), 5u);
  for (std::size_t i = 1; i < alerts["alerts"].size(); ++i) {
    EXPECT_GE(alerts["alerts"][i - 1]["stamp_ns"].get<std::uint64_t>(),
              alerts["alerts"][i]["stamp_ns"].get<std::uint64_t>());  // newest first
  }
  const json robots = get_json("/api/robots");
  ASSERT_EQ(robots["robots"].size(), std::size_t(kRobots));
  EXPECT_EQ(robots["robots"][0]["counts"]["episodes"], kEpisodes / kRobots);
  EXPECT_EQ(robots["robots"][0]["recent"][0]["outcome"], "running");
  EXPECT_TRUE(robots["robots"][0]["recent"][0].contains("score_fused"));
  EXPECT_TRUE(robots["robots"][0]["recent"][1]["score_fused"].is_number());
  ASSERT_FALSE(robots["robots"][0]["latest_history"].empty());
  const json& point = robots["robots"][0]["latest_history"].back();
  ASSERT_EQ(point.size(), 9u);  // step, U and delta of perturbation and sampling, then the newer
  EXPECT_NEAR(point[8].get<double>(), 2.302585, 1e-6);
  EXPECT_GE(point[6].get<double>(), 0.0);
  const json f = get_json("/api/facets");
  EXPECT_EQ(f["robots"].size(), std::size_t(kRobots));
  const json runs = get_json("/api/eval-runs");
  ASSERT_EQ(runs["runs"].size(), 2u);
  const json run = get_json("/api/eval-runs/" + runs["runs"][0]["run_id"].get<std::string>());
  EXPECT_TRUE(run["results"]["table1"].is_array());
  EXPECT_TRUE(run["results"]["roc"].is_object());
  const json reports = get_json("/api/replay-reports");
  ASSERT_EQ(reports["reports"].size(), 1u);
  const json rep =
      get_json("/api/replay-reports/" + reports["reports"][0]["report_id"].get<std::string>());
  EXPECT_TRUE(rep["report"]["episodes"].is_array());
}

TEST_F(DashboardTest, StaticFilesHaveContentTypesAndCacheHeaders) {
  struct Case {
    const char* path;
    const char* type;
  };
  for (const Case& c :
       {Case{"/", "text/html; charset=utf-8"}, Case{"/episodes.html", "text/html; charset=utf-8"},
        Case{"/js/common.js", "text/javascript; charset=utf-8"},
        Case{"/css/app.css", "text/css; charset=utf-8"}}) {
    auto res = client_->Get(c.path);
    ASSERT_TRUE(res) << c.path;
    EXPECT_EQ(res->status, 200) << c.path;
    EXPECT_EQ(res->get_header_value("Content-Type"), c.type) << c.path;
    EXPECT_EQ(res->get_header_value("Cache-Control"), "no-cache") << c.path;
    EXPECT_EQ(res->get_header_value("X-Content-Type-Options"), "nosniff") << c.path;
    const std::string etag = res->get_header_value("ETag");
    ASSERT_FALSE(etag.empty());
    auto again = client_->Get(c.path, {{"If-None-Match", etag}});
    ASSERT_TRUE(again);
    EXPECT_EQ(again->status, 304) << c.path;
  }
  auto api = client_->Get("/api/episodes");
  ASSERT_TRUE(api);
  EXPECT_EQ(api->get_header_value("Cache-Control"), "no-store");
  auto missing = client_->Get("/no-such-page.html");
  ASSERT_TRUE(missing);
  EXPECT_EQ(missing->status, 404);
}

TEST_F(DashboardTest, PathTraversalAndAbsolutePathsAreRefused) {
  // A secret next to the web root that traversal would reach.
  const auto web = DashboardEnv::dir / "web";
  std::filesystem::create_directories(web / "sub");
  std::ofstream(web / "index.html") << "<!doctype html><title>t</title>";
  std::ofstream(DashboardEnv::dir / "secret.txt") << "SECRET";
  std::ofstream(web / ".hidden") << "SECRET";
  DashboardConfig c;
  c.web_root = web.string();
  start(c);
  for (const char* path :
       {"/../secret.txt", "/sub/../../secret.txt", "/%2e%2e/secret.txt", "/%2E%2E/secret.txt",
        "/sub/%2e%2e/%2e%2e/secret.txt", "/..%2fsecret.txt", "/..%5csecret.txt", "//etc/passwd",
        "/%2Fetc%2Fpasswd", "/.hidden", "/sub/./../index.html", "/%00index.html"}) {
    auto res = client_->Get(path);
    ASSERT_TRUE(res) << path;
    EXPECT_TRUE(res->status == 400 || res->status == 404) << path << " -> " << res->status;
    EXPECT_EQ(res->body.find("SECRET"), std::string::npos) << path;
    EXPECT_EQ(res->body.find("root:"), std::string::npos) << path;
  }
  auto ok = client_->Get("/index.html");
  ASSERT_TRUE(ok);
  EXPECT_EQ(ok->status, 200);
}

TEST_F(DashboardTest, OversizedQueriesAreRefused) {
  const std::string long_value(300, 'a');
  expect_error("/api/episodes?robot=" + long_value, 400, "longer than");
  std::string many = "/api/episodes?";
  for (int i = 0; i < 40; ++i) {
    many += 'p';
    many += std::to_string(i);
    many += "=x&";
  }
  expect_error(many, 400, "too many parameters");
  auto huge = client_->Get(("/api/episodes?robot=" + std::string(5000, 'b')).c_str());
  ASSERT_TRUE(huge);
  EXPECT_EQ(huge->status, 414);
  auto giant = client_->Get(("/api/episodes?robot=" + std::string(20000, 'c')).c_str());
  if (giant) {
    EXPECT_GE(giant->status, 400);  // httplib's own limit (it may just close)
  }
  EXPECT_EQ(get_json("/api/status")["database"]["ok"], true);  // and the server lives on
}

TEST_F(DashboardTest, MissingDatabaseIs503NotACrash) {
  DashboardConfig c;
  c.db_path = (DashboardEnv::dir / "not-yet.db").string();
  start(c);
  expect_error("/api/episodes", 503, "database unavailable");
  const json status = get_json("/api/status");
  EXPECT_FALSE(status["database"]["ok"].get<bool>());
  EXPECT_TRUE(get_json("/api/robots")["robots"].empty());
}

// Reads an SSE stream on its own thread, collecting `event:` / `data:` pairs.
class SseReader {
 public:
  SseReader(int port, const std::string& path) : client_("127.0.0.1", port) {
    client_.set_read_timeout(20, 0);
    thread_ = std::thread([this, path] {
      auto res = client_.Get(path.c_str(), [this](const char* data, std::size_t n) {
        std::lock_guard lock(mutex_);
        buffer_.append(data, n);
        return !stop_;
      });
      std::lock_guard lock(mutex_);
      status_ = res ? res->status : -1;
      finished_ = true;
    });
  }
  ~SseReader() {
    stop_ = true;
    client_.stop();
    thread_.join();
  }
  bool wait_for(const std::string& text, std::chrono::milliseconds timeout) {
    const auto end = std::chrono::steady_clock::now() + timeout;
    while (std::chrono::steady_clock::now() < end) {
      {
        std::lock_guard lock(mutex_);
        if (buffer_.find(text) != std::string::npos) return true;
        if (finished_) return false;
      }
      std::this_thread::sleep_for(5ms);
    }
    return false;
  }
  std::string text() {
    std::lock_guard lock(mutex_);
    return buffer_;
  }

 private:
  httplib::Client client_;
  std::thread thread_;
  std::mutex mutex_;
  std::string buffer_;
  std::atomic<bool> stop_{false};
  bool finished_ = false;
  int status_ = 0;
};

TEST_F(DashboardTest, SseDeliversAFailureAlertPublishedOnDds) {
  constexpr int kDomain = 81;
  DashboardConfig c;
  c.domain = kDomain;
  c.live = true;
  start(c);
  SseReader sse(server_->port(), "/api/events");
  ASSERT_TRUE(sse.wait_for("event: hello", 5s)) << sse.text();

  dds::ParticipantOptions options;
  options.domain_id = kDomain;
  options.name = "dashboard-test-robot";
  dds::Participant robot(options);
  auto alerts = robot.make_writer<topics::FailureAlert>();
  for (int i = 0; i < 500 && alerts.matched_readers() < 1; ++i) std::this_thread::sleep_for(10ms);
  ASSERT_GE(alerts.matched_readers(), 1);
  topics::FailureAlert a;
  a.robot_id("robot-9");
  a.version(topics::TOPIC_VERSION);
  a.episode_id("robot-9-live-1");
  a.step(124);
  a.stamp_ns(dds::now_ns());
  a.method("perturbation");
  a.score(0.031);
  a.threshold(0.012);
  a.alpha(0.1);
  a.max_steps(300);
  const auto sent = std::chrono::steady_clock::now();
  ASSERT_TRUE(alerts.write(a));
  ASSERT_TRUE(sse.wait_for("robot-9-live-1", 5s)) << sse.text();
  // Not a timing assertion (tests never assert wall-clock time); printed for the record.
  std::printf(
      "alert on DDS -> SSE client: %.1f ms\n",
      std::chrono::duration<double, std::milli>(std::chrono::steady_clock::now() - sent).count());
  const std::string text = sse.text();
  const auto at = text.find("event: alert");
  ASSERT_NE(at, std::string::npos) << text;
  const auto data = text.find("data: ", at);
  const json alert = json::parse(text.substr(data + 6, text.find('\n', data) - data - 6));
  EXPECT_EQ(alert["robot_id"], "robot-9");
  EXPECT_EQ(alert["step"], 124);
  EXPECT_EQ(alert["method"], "perturbation");
  EXPECT_DOUBLE_EQ(alert["score"].get<double>(), 0.031);
  // The fleet view knows the robot now, though the database has never heard of it.
  const json robots = get_json("/api/robots");
  bool found = false;
  for (const auto& r : robots["robots"]) {
    if (r["robot_id"] == "robot-9") {
      found = true;
      EXPECT_EQ(r["live"]["alert"]["step"], 124);
    }
  }
  EXPECT_TRUE(found);
}

TEST_F(DashboardTest, TheBridgeRefusesMalformedSamplesAndShowsNoneOfThem) {
  constexpr int kDomain = 113;
  DashboardConfig c;
  c.domain = kDomain;
  c.live = true;
  start(c);
  dds::ParticipantOptions options;
  options.domain_id = kDomain;
  options.name = "dashboard-test-foreign";
  dds::Participant foreign(options);
  auto events = foreign.make_writer<topics::EpisodeEvent>();
  auto alerts = foreign.make_writer<topics::FailureAlert>();
  for (int i = 0; i < 500 && (events.matched_readers() < 1 || alerts.matched_readers() < 1); ++i)
    std::this_thread::sleep_for(10ms);
  ASSERT_GE(events.matched_readers(), 1);
  ASSERT_GE(alerts.matched_readers(), 1);
  topics::EpisodeEvent e;
  e.robot_id("");  // once listed as a robot named ""
  e.version(topics::TOPIC_VERSION);
  e.episode_id("nameless-1");
  e.phase(topics::EPISODE_START);
  e.max_steps(300);
  ASSERT_TRUE(events.write(e));
  topics::FailureAlert a;
  a.robot_id("robot-nan");
  a.version(topics::TOPIC_VERSION);
  a.episode_id("robot-nan-1");
  a.method("perturbation");
  a.score(std::nan(""));
  a.threshold(0.01);
  a.alpha(0.1);
  a.max_steps(300);
  ASSERT_TRUE(alerts.write(a));
  e.robot_id("robot-ok");
  e.episode_id("robot-ok-1");
  ASSERT_TRUE(events.write(e));
  // Until the good event is shown and both bad samples are counted (two topics: no order).
  json status;
  std::set<std::string> ids;
  for (int i = 0; i < 500; ++i) {
    status = get_json("/api/status");
    ids.clear();
    const json robots = get_json("/api/robots");
    for (const auto& r : robots["robots"]) ids.insert(r["robot_id"].get<std::string>());
    if (status["live"]["dropped"] == 2 && ids.count("robot-ok")) break;
    std::this_thread::sleep_for(10ms);
  }
  EXPECT_EQ(status["live"]["dropped"], 2);
  EXPECT_EQ(status["live"]["received"], 1);
  EXPECT_TRUE(ids.count("robot-ok"));
  EXPECT_FALSE(ids.count(""));
  EXPECT_FALSE(ids.count("robot-nan"));
}

TEST_F(DashboardTest, SseClientsBeyondTheBoundGet503AndTheApiStillAnswers) {
  DashboardConfig c;
  c.max_sse_clients = 2;
  start(c);
  SseReader a(server_->port(), "/api/events"), b(server_->port(), "/api/events");
  ASSERT_TRUE(a.wait_for("event: hello", 5s));
  ASSERT_TRUE(b.wait_for("event: hello", 5s));
  expect_error("/api/events", 503, "too many live clients");
  EXPECT_EQ(get_json("/api/episodes?limit=1")["total"], kEpisodes);
  // Events published on the hub reach both streams.
  server_->hub().publish("alert", {{"robot_id", "robot-x"}, {"episode_id", "hub-direct"}});
  EXPECT_TRUE(a.wait_for("hub-direct", 5s));
  EXPECT_TRUE(b.wait_for("hub-direct", 5s));
}

TEST_F(DashboardTest, SseTopicFilterAndStopEndsStreams) {
  SseReader only_alerts(server_->port(), "/api/events?topics=alert");
  ASSERT_TRUE(only_alerts.wait_for("event: hello", 5s));
  server_->hub().publish("uncertainty", {{"episode_id", "score-only"}});
  server_->hub().publish("alert", {{"episode_id", "the-alert"}});
  ASSERT_TRUE(only_alerts.wait_for("the-alert", 5s));
  EXPECT_EQ(only_alerts.text().find("score-only"), std::string::npos);
  const auto t0 = std::chrono::steady_clock::now();
  server_->stop();  // must not hang on the open stream
  EXPECT_LT(std::chrono::steady_clock::now() - t0, 10s);
}

// A client socket that sends exactly the bytes it is given: a slowloris, a forged Host,
// a target no client library would send.
class RawConnection {
 public:
  explicit RawConnection(int port) {
    fd_ = ::socket(AF_INET, SOCK_STREAM | SOCK_CLOEXEC, 0);
    sockaddr_in a{};
    a.sin_family = AF_INET;
    a.sin_port = htons(std::uint16_t(port));
    a.sin_addr.s_addr = htonl(INADDR_LOOPBACK);
    connected_ = ::connect(fd_, reinterpret_cast<sockaddr*>(&a), sizeof a) == 0;
  }
  ~RawConnection() { ::close(fd_); }
  RawConnection(const RawConnection&) = delete;
  RawConnection& operator=(const RawConnection&) = delete;

  bool send(const std::string& text) {
    return connected_ &&
           ::send(fd_, text.data(), text.size(), MSG_NOSIGNAL) == ssize_t(text.size());
  }
  // What arrives until the server closes the connection, or `timeout` passes (then
  // closed() is false).
  std::string read_until_closed(std::chrono::milliseconds timeout) {
    const auto end = std::chrono::steady_clock::now() + timeout;
    std::string in;
    while (connected_) {
      const auto left = std::chrono::duration_cast<std::chrono::milliseconds>(
          end - std::chrono::steady_clock::now());
      pollfd p{fd_, POLLIN, 0};
      if (left.count() <= 0 || ::poll(&p, 1, int(left.count())) <= 0) break;
      char buffer[4096];
      const ssize_t n = ::recv(fd_, buffer, sizeof buffer, 0);
      if (n <= 0) {
        closed_ = true;
        break;
      }
      in.append(buffer, std::size_t(n));
    }
    return in;
  }
  bool closed() const { return closed_; }

 private:
  int fd_ = -1;
  bool connected_ = false;
  bool closed_ = false;
};

struct RawResponse {
  int status = 0;
  std::string head;  // status line and header fields
  std::string body;
};

RawResponse parse_response(const std::string& text) {
  RawResponse r;
  const auto end = text.find("\r\n\r\n");
  if (text.size() < 12 || end == std::string::npos) return r;
  r.status = std::atoi(text.c_str() + 9);
  r.head = text.substr(0, end);
  r.body = text.substr(end + 4);
  return r;
}

// One request on its own connection (`Connection: close`), answered in full.
RawResponse exchange(int port, const std::string& target, const std::string& host_line) {
  RawConnection c(port);
  EXPECT_TRUE(c.send("GET " + target + " HTTP/1.1\r\n" + host_line + "Connection: close\r\n\r\n"));
  const std::string text = c.read_until_closed(5s);
  EXPECT_TRUE(c.closed()) << target;
  return parse_response(text);
}

void expect_json_error(const RawResponse& r, int status, const std::string& words,
                       const std::string& what) {
  EXPECT_EQ(r.status, status) << what << ": " << r.head;
  EXPECT_NE(r.head.find("Content-Type: application/json; charset=utf-8"), std::string::npos)
      << what;
  const json body = json::parse(r.body, nullptr, false);
  ASSERT_TRUE(body.is_object()) << what << ": " << r.body;
  EXPECT_EQ(body["status"], status) << what;
  EXPECT_NE(body["error"].get<std::string>().find(words), std::string::npos)
      << what << ": " << body["error"];
}

TEST_F(DashboardTest, AHeaderThatMissesItsDeadlineIsClosedWhileTheApiAnswers) {
  DashboardConfig c;
  c.api_threads = 1;  // more slow clients than workers: none of them may hold one
  c.header_timeout = 1000ms;
  start(c);
  const auto t0 = std::chrono::steady_clock::now();
  std::vector<std::unique_ptr<RawConnection>> slow;
  for (int i = 0; i < 8; ++i) {
    slow.push_back(std::make_unique<RawConnection>(server_->port()));
    ASSERT_TRUE(slow.back()->send("GET /api/status HTTP/1.1\r\nHost: 127.0.0.1\r\n"));
  }
  // A header line every 100 ms, far more often than any per-read timeout, for the first
  // 400 ms of the 1000 ms deadline: meanwhile the single API worker answers.
  for (int round = 0; round < 4; ++round) {
    for (auto& s : slow) ASSERT_TRUE(s->send("X-Slow-" + std::to_string(round) + ": 1\r\n"));
    EXPECT_EQ(get_json("/api/episodes?limit=1")["total"], kEpisodes);
    std::this_thread::sleep_for(100ms);
  }
  for (auto& s : slow) {
    const RawResponse r = parse_response(s->read_until_closed(10s));
    EXPECT_TRUE(s->closed());
    EXPECT_EQ(r.status, 408);
  }
  // Not before the deadline (it counts from the accept, after t0).
  EXPECT_GE(std::chrono::steady_clock::now() - t0, c.header_timeout);
  const json http = get_json("/api/status")["http"];
  EXPECT_EQ(http["header_timeouts"], 8);
}

TEST_F(DashboardTest, SseBeyondTheLimitIsRefusedAtOnceWithoutHoldingAWorker) {
  DashboardConfig c;
  c.max_sse_clients = 1;
  c.api_threads = 1;
  // Far above the time the refusals may take: a close that came from a timeout would
  // show as a connection still open after read_until_closed's 5 s.
  c.header_timeout = 30s;
  c.idle_timeout = 30s;
  start(c);
  SseReader stream(server_->port(), "/api/events");
  ASSERT_TRUE(stream.wait_for("event: hello", 5s));
  std::vector<std::unique_ptr<RawConnection>> refused;
  for (int i = 0; i < 10; ++i) {
    refused.push_back(std::make_unique<RawConnection>(server_->port()));
    // Keep-alive requested (HTTP/1.1 default): the server closes anyway.
    ASSERT_TRUE(refused.back()->send("GET /api/events HTTP/1.1\r\nHost: 127.0.0.1\r\n\r\n"));
  }
  for (auto& r : refused) {
    const RawResponse response = parse_response(r->read_until_closed(5s));
    EXPECT_TRUE(r->closed());
    expect_json_error(response, 503, "too many live clients", "/api/events");
    EXPECT_NE(response.head.find("Retry-After: 5"), std::string::npos);
  }
  EXPECT_EQ(server_->sse_clients(), 1);
  EXPECT_EQ(get_json("/api/episodes?limit=1")["total"], kEpisodes);  // the one worker is free
  EXPECT_EQ(get_json("/api/status")["http"]["refused"]["sse"], 10);
}

TEST_F(DashboardTest, AForeignHostIsRefusedWith421) {
  DashboardConfig c;
  c.allowed_hosts = {"dash.lab"};
  start(c);
  const int port = server_->port();
  for (const std::string host : {"127.0.0.1", "127.0.0.1:8080", "localhost", "LOCALHOST:1",
                                 "localhost.", "[::1]:9", "dash.lab", "Dash.Lab:80"}) {
    const RawResponse r = exchange(port, "/api/episodes?limit=1", "Host: " + host + "\r\n");
    EXPECT_EQ(r.status, 200) << host << ": " << r.body;
  }
  for (const std::string host : {"evil.example", "localhost.evil.example", "127.0.0.1.nip.io",
                                 "dash.lab.evil", "[::2]", "localhost:x", "", "a b"}) {
    expect_json_error(exchange(port, "/api/episodes", "Host: " + host + "\r\n"), 421,
                      "not this dashboard", host);
    expect_json_error(exchange(port, "/", "Host: " + host + "\r\n"), 421, "not this dashboard",
                      "the pages, " + host);
  }
  expect_json_error(exchange(port, "/api/status", ""), 400, "missing Host", "no Host");
  expect_json_error(exchange(port, "/api/status", "Host: localhost\r\nHost: evil.example\r\n"), 400,
                    "more than one Host", "two Hosts");
}

TEST_F(DashboardTest, MalformedPercentEncodingIs400) {
  const int port = server_->port();
  for (const std::string target :
       {"/api/episodes?robot=%zz", "/api/episodes?robot=%ff", "/api/episodes?robot=%f",
        "/api/episodes?robot=%", "/api/episodes/%zz", "/index%ff.html", "/%c0%ae%c0%ae/etc"}) {
    expect_json_error(exchange(port, target, "Host: 127.0.0.1\r\n"), 400, "percent-encoding",
                      target);
  }
  // Well-formed UTF-8 passes: no robot is called "é".
  const RawResponse ok = exchange(port, "/api/episodes?robot=%C3%A9", "Host: 127.0.0.1\r\n");
  EXPECT_EQ(ok.status, 200) << ok.body;
  EXPECT_EQ(json::parse(ok.body)["total"], 0);
}

TEST_F(DashboardTest, TooLongTargetsAre414WithTheJsonBody) {
  // Ours (4096) and beyond cpp-httplib's own limit (8192): both answered by the front.
  for (const std::size_t length : {5000u, 9000u, 20000u}) {
    const std::string target = "/api/episodes?robot=" + std::string(length, 'b');
    expect_json_error(exchange(server_->port(), target, "Host: 127.0.0.1\r\n"), 414,
                      "longer than 4096", std::to_string(length) + " bytes");
  }
  expect_json_error(exchange(server_->port(), "/api/status",
                             "Host: 127.0.0.1\r\nX-Big: " + std::string(20000, 'h') + "\r\n"),
                    431, "header longer than", "a 20 kB header");
  expect_json_error(exchange(server_->port(), "/api/status",
                             "Host: 127.0.0.1\r\nX-Big: " + std::string(9000, 'h') + "\r\n"),
                    431, "header line longer than", "a 9 kB header line");
  EXPECT_EQ(get_json("/api/status")["database"]["ok"], true);
}

TEST(FrontRules, HostNamesAndPercentEncoding) {
  EXPECT_EQ(host_name("LocalHost:8080"), "localhost");
  EXPECT_EQ(host_name("[0:0::1]:80"), "::1");
  EXPECT_EQ(host_name("::1"), "");  // an IPv6 literal needs brackets
  EXPECT_EQ(host_name("evil.example:"), "");
  const auto loopback = accepted_host_names("127.0.0.1", {"Dash.Lab"});
  EXPECT_EQ(loopback, (std::set<std::string>{"127.0.0.1", "::1", "dash.lab", "localhost"}));
  char hostname[256] = {};
  ASSERT_EQ(::gethostname(hostname, sizeof hostname - 1), 0);
  std::string name = hostname;
  std::transform(name.begin(), name.end(), name.begin(), ::tolower);
  const auto any = accepted_host_names("0.0.0.0", {});
  EXPECT_TRUE(any.count(name)) << name;
  EXPECT_TRUE(any.count("127.0.0.1"));
  EXPECT_TRUE(any.count("localhost"));
  EXPECT_TRUE(valid_percent_encoding("/a%20b?x=%C3%A9&y=%2F"));
  EXPECT_FALSE(valid_percent_encoding("/a%zz"));
  EXPECT_FALSE(valid_percent_encoding("/a%ff"));
  EXPECT_FALSE(valid_percent_encoding("/a%ED%A0%80"));  // a UTF-16 surrogate
  EXPECT_FALSE(valid_percent_encoding("/a%2"));
}

// The dashboard as a user who can write neither the database nor its directory: root's
// file, mode 0644, in a 0755 directory; once after its writer closed it (no -wal, no
// -shm) and once while a writer has it open (root's -wal and -shm, mode 0644). CI runs
// tests as root: the check runs in a child of this binary as `nobody` (setpriv).
TEST(ReadOnlyWal, TheDashboardReadsADatabaseItCannotWrite) {
  if (const char* db = std::getenv(DashboardEnv::kReadOnlyChildDb)) {
    ASSERT_NE(::geteuid(), 0u) << "the child must not run as root";
    EXPECT_NE(::access(std::filesystem::path(db).parent_path().c_str(), W_OK), 0);
    DashboardConfig c;
    c.db_path = db;
    c.port = 0;
    c.live = false;
    DashboardServer server(c);
    server.start();
    httplib::Client client("127.0.0.1", server.port());
    auto res = client.Get("/api/episodes?limit=1");
    ASSERT_TRUE(res);
    ASSERT_EQ(res->status, 200) << res->body;
    EXPECT_EQ(json::parse(res->body)["total"], 6);
    return;
  }
  if (::geteuid() != 0) GTEST_SKIP() << "needs root to run the check as another user";
  if (::access("/usr/bin/setpriv", X_OK) != 0) GTEST_SKIP() << "no /usr/bin/setpriv (util-linux)";
  const passwd* nobody = ::getpwnam("nobody");
  if (!nobody) GTEST_SKIP() << "no user 'nobody'";

  namespace fs = std::filesystem;
  const auto readable = fs::perms::owner_all | fs::perms::group_read | fs::perms::group_exec |
                        fs::perms::others_read | fs::perms::others_exec;
  const fs::path dir = DashboardEnv::dir / "readonly";
  fs::create_directories(dir);
  fs::permissions(DashboardEnv::dir, readable);
  fs::permissions(dir, readable);
  const std::string db = (dir / "episodes.db").string();
  FixtureOptions o;
  o.robots = 2;
  o.episodes = 6;
  o.frame_every = 0;
  ASSERT_TRUE(write_fixture(db, o).ok());
  fs::permissions(db, fs::perms::owner_read | fs::perms::owner_write | fs::perms::group_read |
                          fs::perms::others_read);

  auto check_as_nobody = [&] {
    const pid_t child = ::fork();
    if (child == 0) {
      ::setenv(DashboardEnv::kReadOnlyChildDb, db.c_str(), 1);
      ::unsetenv("GTEST_OUTPUT");  // nobody could not write the report
      const std::string uid = "--reuid=" + std::to_string(nobody->pw_uid);
      const std::string gid = "--regid=" + std::to_string(nobody->pw_gid);
      const std::string self = fs::read_symlink("/proc/self/exe").string();
      ::execl("/usr/bin/setpriv", "setpriv", uid.c_str(), gid.c_str(), "--clear-groups",
              self.c_str(), "--gtest_filter=ReadOnlyWal.*", static_cast<char*>(nullptr));
      ::_exit(127);
    }
    int status = 0;
    ::waitpid(child, &status, 0);
    return WIFEXITED(status) ? WEXITSTATUS(status) : -1;
  };
  ASSERT_FALSE(fs::exists(db + "-wal"));
  ASSERT_FALSE(fs::exists(db + "-shm"));
  EXPECT_EQ(check_as_nobody(), 0) << "writer closed: no -wal, no -shm";
  {
    auto writer = storage::Database::open(db);
    ASSERT_TRUE(writer.ok()) << writer.status().message();
    writer.value()->exec("INSERT OR REPLACE INTO meta(key, value) VALUES ('test', 'open')");
    ASSERT_TRUE(fs::exists(db + "-shm"));
    EXPECT_EQ(check_as_nobody(), 0) << "writer open: root's -wal and -shm, mode 0644";
  }
}

TEST(LiveHub, NumbersEventsAndWaitsForNewOnes) {
  LiveHub hub(3);
  EXPECT_TRUE(hub.wait_after(0, 10ms).empty());
  for (int i = 0; i < 5; ++i) hub.publish("alert", {{"i", i}});
  const auto events = hub.wait_after(0, 10ms);
  ASSERT_EQ(events.size(), 3u);  // the buffer keeps the last three
  EXPECT_EQ(events.front().id, 3u);
  EXPECT_EQ(events.back().id, 5u);
  EXPECT_EQ(events.back().data, R"({"i":4})");
  std::thread later([&] {
    std::this_thread::sleep_for(20ms);
    hub.publish("episode", {{"x", 1}});
  });
  const auto next = hub.wait_after(5, 5s);
  later.join();
  ASSERT_EQ(next.size(), 1u);
  EXPECT_EQ(next[0].type, "episode");
  hub.close();
  EXPECT_TRUE(hub.wait_after(0, 5s).empty());
}

TEST(FleetState, FollowsEpisodesScoresAndAlerts) {
  FleetState fleet;
  fleet.on_episode({{"robot_id", "r"}, {"episode_id", "e1"}, {"phase", "start"}});
  fleet.on_uncertainty({{"robot_id", "r"},
                        {"episode_id", "e1"},
                        {"step", 4},
                        {"perturbation", {{"U", 0.01}, {"threshold", 0.02}}},
                        {"sampling", nullptr}});
  fleet.on_alert({{"robot_id", "r"}, {"episode_id", "e1"}, {"step", 4}});
  auto s = fleet.snapshot().at("r");
  EXPECT_TRUE(s["running"].get<bool>());
  ASSERT_EQ(s["history"].size(), 1u);
  // [step, U_pert, U_samp, delta_pert, delta_samp, U_cons, U_fused, delta_cons, delta_fused]
  EXPECT_EQ(s["history"][0],
            json({4, 0.01, nullptr, 0.02, nullptr, nullptr, nullptr, nullptr, nullptr}));
  fleet.on_uncertainty({{"robot_id", "r"},
                        {"episode_id", "e1"},
                        {"step", 8},
                        {"perturbation", {{"U", 0.011}, {"threshold", 0.02}}},
                        {"sampling", nullptr},
                        {"consistency", {{"U", 0.004}, {"threshold", nullptr}}},
                        {"fused", {{"U", 1.5}, {"threshold", 2.302585}}}});
  s = fleet.snapshot().at("r");
  ASSERT_EQ(s["history"].size(), 2u);
  EXPECT_EQ(s["history"][1],
            json({8, 0.011, nullptr, 0.02, nullptr, 0.004, 1.5, nullptr, 2.302585}));
  EXPECT_EQ(s["alert"]["step"], 4);
  fleet.on_episode(
      {{"robot_id", "r"}, {"episode_id", "e1"}, {"phase", "end"}, {"outcome", "failure"}});
  s = fleet.snapshot().at("r");
  EXPECT_FALSE(s["running"].get<bool>());
  EXPECT_EQ(s["outcome"], "failure");
  fleet.on_episode({{"robot_id", "r"}, {"episode_id", "e2"}, {"phase", "start"}});
  s = fleet.snapshot().at("r");
  EXPECT_TRUE(s["history"].empty());
  EXPECT_TRUE(s["alert"].is_null());
}

TEST_F(DashboardTest, TimeRangesAreValidatedAtTheBoundary) {
  expect_error("/api/episodes?since=20&until=10", 400, "'since' (20) is after 'until' (10)");
  expect_error("/api/alerts?since=20&until=10", 400, "is after 'until'");
  expect_error("/api/robots?since=20&until=10", 400, "is after 'until'");
  expect_error("/api/alerts?until=yesterday", 400, "parameter 'until' must be an integer");
  expect_error("/api/robots?since=-1", 400, "parameter 'since' must be an integer");
  expect_error("/api/episodes.csv?until=1e9", 400, "parameter 'until' must be an integer");
  expect_error("/api/robots?window=1h", 400, "unknown parameter 'window'");
  // A window in the future holds no episode and no alert; the robots are still listed.
  const std::string future = std::to_string(std::uint64_t(INT64_MAX) - 1);
  EXPECT_EQ(get_json("/api/episodes?since=" + future)["total"], 0);
  EXPECT_EQ(get_json("/api/alerts?since=" + future)["total"], 0);
  const json robots = get_json("/api/robots?since=" + future);
  ASSERT_EQ(robots["robots"].size(), std::size_t(kRobots));
  EXPECT_EQ(robots["robots"][0]["counts"]["episodes"], 0);
  EXPECT_EQ(robots["window"]["since_ns"].get<std::uint64_t>(), std::uint64_t(INT64_MAX) - 1);
  // until bounds the alerts: everything up to the newest alert, nothing before the oldest.
  const json all = get_json("/api/alerts?limit=500");
  ASSERT_GT(all["total"].get<int>(), 1);
  const auto newest = all["alerts"][0]["stamp_ns"].get<std::uint64_t>();
  const auto oldest = all["alerts"].back()["stamp_ns"].get<std::uint64_t>();
  EXPECT_EQ(get_json("/api/alerts?until=" + std::to_string(newest))["total"], all["total"]);
  EXPECT_EQ(get_json("/api/alerts?until=" + std::to_string(oldest - 1))["total"], 0);
  EXPECT_EQ(get_json("/api/alerts?since=" + std::to_string(oldest) +
                     "&until=" + std::to_string(oldest))["total"],
            1);
}

TEST_F(DashboardTest, AlertsAreOneRowPerEpisodeWithEachMethod) {
  const json j = get_json("/api/alerts?limit=500");
  std::set<std::string> episodes;
  bool both = false;
  for (const auto& a : j["alerts"]) {
    EXPECT_TRUE(episodes.insert(a["episode_id"].get<std::string>()).second)
        << a["episode_id"] << " is listed twice";
    ASSERT_FALSE(a["methods"].empty());
    EXPECT_EQ(a["method"], a["methods"][0]["method"]);  // the first alert on top
    EXPECT_EQ(a["stamp_ns"], a["methods"][0]["stamp_ns"]);
    both = both || a["methods"].size() >= 2;
  }
  EXPECT_EQ(j["total"].get<std::size_t>(), episodes.size());
  EXPECT_TRUE(both) << "the fixture has no episode where two methods alerted";
  // With a method filter, only that method's alerts; each of the four methods has some.
  for (const char* method : {"perturbation", "sampling", "consistency", "fused"}) {
    const json only = get_json(std::string("/api/alerts?limit=500&method=") + method);
    EXPECT_GT(only["total"].get<int>(), 0) << method;
    for (const auto& a : only["alerts"]) {
      ASSERT_EQ(a["methods"].size(), 1u);
      EXPECT_EQ(a["methods"][0]["method"], method);
    }
  }
  expect_error("/api/alerts?method=magic", 400, "perturbation, sampling, consistency or fused");
}

TEST_F(DashboardTest, EpisodeRowsNameTheirTaskAndAlertingMethods) {
  const json j = get_json("/api/episodes?alerted=true&limit=500");
  ASSERT_GT(j["total"].get<int>(), 0);
  for (const auto& e : j["episodes"]) {
    EXPECT_FALSE(e["task_name"].get<std::string>().empty()) << e["suite"] << " task " << e["task"];
    ASSERT_FALSE(e["alerts"].empty()) << e["episode_id"];
    for (const auto& a : e["alerts"]) {
      EXPECT_TRUE(a["method"] == "perturbation" || a["method"] == "sampling" ||
                  a["method"] == "consistency" || a["method"] == "fused")
          << a["method"];
    }
  }
  EXPECT_TRUE(get_json("/api/facets")["task_names"].contains("goal"));
}

TEST_F(DashboardTest, ThresholdsAreThoseTheStepsRecorded) {
  const json j = get_json("/api/thresholds");
  ASSERT_EQ(j["recorded"].size(), 4u);  // one model, four methods, in the pages' order
  const std::map<std::string, double> delta = {{"perturbation", 0.012},
                                               {"sampling", 0.02},
                                               {"consistency", 0.015},
                                               {"fused", -std::log(0.1)}};
  std::vector<std::string> methods;
  for (const auto& t : j["recorded"]) {
    methods.push_back(t["method"]);
    EXPECT_EQ(t["model_id"], "qualm-vla-s");
    EXPECT_DOUBLE_EQ(t["delta"].get<double>(), delta.at(t["method"])) << t["method"];
    EXPECT_DOUBLE_EQ(t["alpha"].get<double>(), 0.1);
    EXPECT_EQ(t["model"]["K"], 5);
  }
  EXPECT_EQ(methods,
            (std::vector<std::string>{"perturbation", "sampling", "consistency", "fused"}));
  expect_error("/api/thresholds?model=x", 400, "unknown parameter 'model'");
}

TEST_F(DashboardTest, FixtureFramesAreSimulatorPngs) {
  const json d = get_json("/api/episodes/robot-1-001000");
  ASSERT_FALSE(d["frames"]["steps"].empty());
  auto res = client_->Get("/api/episodes/robot-1-001000/frames/0/agentview");
  ASSERT_TRUE(res);
  ASSERT_EQ(res->status, 200);
  const std::string& png = res->body;
  ASSERT_GT(png.size(), 33u);
  EXPECT_EQ(png.substr(1, 3), "PNG");
  EXPECT_EQ(std::uint8_t(png[19]), 96);  // IHDR width (FixtureOptions::frame_size)
  // The scene's instruction, not a canned one: the frames and the text agree.
  EXPECT_FALSE(d["episode"]["instruction"].get<std::string>().empty());
}

// The quoting itself: base_test (Table.CsvQuotesPerRfc4180).
TEST_F(DashboardTest, EpisodesExportAsCsvWithTheListsFilters) {
  auto res = client_->Get("/api/episodes.csv?outcome=failure&sort=episode_id&order=asc");
  ASSERT_TRUE(res);
  ASSERT_EQ(res->status, 200) << res->body;
  EXPECT_EQ(res->get_header_value("Content-Type"), "text/csv; charset=utf-8; header=present");
  EXPECT_NE(res->get_header_value("Content-Disposition").find("episodes.csv"), std::string::npos);
  const std::string& csv = res->body;
  ASSERT_TRUE(csv.starts_with("episode_id,robot_id,started_utc,"));
  // The newer methods' scores after the older columns, whose places do not move.
  EXPECT_NE(csv.find(",alert_methods,score_consistency,score_fused,early_consistency,"
                     "early_fused\r\n"),
            std::string::npos);
  const json list = get_json("/api/episodes?outcome=failure&sort=episode_id&order=asc&limit=500");
  std::size_t lines = 0;
  for (std::size_t at = 0; (at = csv.find("\r\n", at)) != std::string::npos; at += 2) ++lines;
  EXPECT_EQ(lines, list["total"].get<std::size_t>() + 1);
  const std::string first = list["episodes"][0]["episode_id"];
  EXPECT_NE(csv.find("\r\n" + first + ","), std::string::npos);
  EXPECT_EQ(csv.find(",success,"), std::string::npos);
  expect_error("/api/episodes.csv?limit=5", 400, "unknown parameter 'limit'");
  expect_error("/api/episodes.csv?outcome=lost", 400, "parameter 'outcome'");
}

TEST_F(DashboardTest, CsvQuotesAnInstructionWithCommasQuotesAndLineBreaks) {
  const std::string db = (DashboardEnv::dir / "quotes.db").string();
  {
    auto w = storage::EpisodeWriter::open(db, {});
    ASSERT_TRUE(w.ok()) << w.status().message();
    w.value()->put(storage::EpisodeStartRecord{"ep,1", "robot-q", "goal", "", 0, 7,
                                               "put the \"cup\", then\r\nthe bowl", 300, "m",
                                               1'797'212'150'000'000'000ull});
    ASSERT_TRUE(w.value()->flush().ok());
  }
  DashboardConfig c;
  c.db_path = db;
  start(c);
  auto res = client_->Get("/api/episodes.csv");
  ASSERT_TRUE(res);
  ASSERT_EQ(res->status, 200) << res->body;
  EXPECT_NE(res->body.find("\r\n\"ep,1\",robot-q,2026-12-14T01:35:50Z,"), std::string::npos)
      << res->body;
  EXPECT_NE(res->body.find(",\"put the \"\"cup\"\", then\r\nthe bowl\","), std::string::npos)
      << res->body;
}

TEST_F(DashboardTest, RobotsSayWhenTheDatabaseIsMissing) {
  DashboardConfig c;
  c.db_path = (DashboardEnv::dir / "not-there.db").string();
  start(c);
  const json j = get_json("/api/robots");
  EXPECT_FALSE(j["database"]["ok"].get<bool>());
  EXPECT_NE(j["database"]["error"].get<std::string>().find("database unavailable"),
            std::string::npos);
  EXPECT_FALSE(j["live_enabled"].get<bool>());
  EXPECT_TRUE(j["robots"].empty());
}

}  // namespace
}  // namespace qualm::dashboard
