// The `qualm` command as a user meets it: exit statuses (0 success, 1 runtime error,
// 2 usage error), messages that start with "qualm: " and name the known values, data on
// stdout only, ISO times, CSV that parses back, and a completion script bash accepts.
// Runs the built binary on a fixture database (no DDS).
#include "services/dashboard/fixture.hpp"

#include <gtest/gtest.h>
#include <nlohmann/json.hpp>

#include <sys/wait.h>

#include <algorithm>
#include <array>
#include <cstdio>
#include <filesystem>
#include <fstream>
#include <regex>
#include <sstream>
#include <string>

namespace {

namespace fs = std::filesystem;

struct Outcome {
  int code = -1;
  std::string out, err;
};

// `args` is pasted into a shell command: the tests pass only literal, quoted words.
Outcome qualm(const std::string& args) {
  const fs::path err = fs::temp_directory_path() / ("qualm-cli-test-" + std::to_string(getpid()));
  const std::string command = std::string(QUALM_BINARY) + " " + args + " 2>" + err.string();
  Outcome r;
  std::FILE* pipe = popen(command.c_str(), "r");
  if (!pipe) return r;
  std::array<char, 4096> buf{};
  for (std::size_t n; (n = std::fread(buf.data(), 1, buf.size(), pipe)) > 0;)
    r.out.append(buf.data(), n);
  const int status = pclose(pipe);
  r.code = WIFEXITED(status) ? WEXITSTATUS(status) : -1;
  std::ifstream in(err);
  r.err.assign(std::istreambuf_iterator<char>(in), {});
  fs::remove(err);
  return r;
}

class Cli : public testing::Test {
 protected:
  static void SetUpTestSuite() {
    dir_ = fs::temp_directory_path() / ("qualm-cli-" + std::to_string(getpid()));
    fs::create_directories(dir_);
    db_ = (dir_ / "fleet.db").string();
    qualm::dashboard::FixtureOptions o;
    o.robots = 2;
    o.episodes = 8;
    o.frame_every = 0;
    ASSERT_TRUE(qualm::dashboard::write_fixture(db_, o).ok());
  }
  static void TearDownTestSuite() { fs::remove_all(dir_); }
  static std::string db() { return "--db '" + db_ + "'"; }

  static inline fs::path dir_;
  static inline std::string db_;
};

TEST_F(Cli, TenErrorCasesExitWithTheirKind) {
  struct Case {
    std::string args;
    int code;
    std::string says;  // in the message
  };
  const Case cases[] = {
      {"", 2, "give a verb: completion, dataset"},
      {"nosuch", 2, "unknown verb 'nosuch'"},
      {"query episodes " + db() + " --limit 0", 2, "--limit"},
      {"query episodes " + db() + " --robot robot-9", 2, "known: robot-1, robot-2"},
      {"query episodes " + db() + " --suite nosuch", 2, "no suite 'nosuch'"},
      {"query episodes " + db() + " --since yesterday", 2, "is not a time"},
      {"query episode " + db() + " no-such-episode", 2, "no episode 'no-such-episode'"},
      {"query alerts " + db() + " --since 1h --until 2h", 2, "is after --until"},
      {"query sql " + db() + " 'select 1; select 2'", 2, "more than one SQL statement"},
      {"query stats --db /nonexistent/fleet.db", 2, "no such database"},
      {"eval run --out '" + (dir_ / "run").string() + "' --suites nosuch --episodes 1", 2,
       "unknown suite"},
      {"eval report '" + dir_.string() + "'", 2, "not a qualm eval run directory"},
  };
  for (const auto& c : cases) {
    const Outcome r = qualm(c.args);
    EXPECT_EQ(r.code, c.code) << "qualm " << c.args << "\n" << r.err;
    EXPECT_EQ(r.err.rfind("qualm: ", 0), 0u) << "qualm " << c.args << "\n" << r.err;
    EXPECT_NE(r.err.find(c.says), std::string::npos) << "qualm " << c.args << "\n" << r.err;
    EXPECT_TRUE(r.out.empty()) << "qualm " << c.args << ": nothing on stdout\n" << r.out;
  }
  // Output that cannot be written is a runtime error, not a silent success.
  const Outcome full = qualm("query episodes " + db() + " --format csv >/dev/full");
  EXPECT_EQ(full.code, 1) << full.err;
  EXPECT_NE(full.err.find("could not write the output"), std::string::npos) << full.err;
  EXPECT_EQ(qualm("--help").code, 0);
  EXPECT_EQ(qualm("--version").code, 0);
}

TEST_F(Cli, TablesPrintIsoTimesAndCsvParsesBack) {
  const Outcome table = qualm("query episodes " + db() + " --limit 3");
  ASSERT_EQ(table.code, 0) << table.err;
  EXPECT_TRUE(std::regex_search(table.out, std::regex(R"(\d{4}-\d\d-\d\dT\d\d:\d\d:\d\dZ)")))
      << table.out;
  EXPECT_EQ(table.out.find("started_ns"), std::string::npos);

  const Outcome csv = qualm("query episode " + db() + " robot-1-001000 --format csv");
  ASSERT_EQ(csv.code, 0) << csv.err;
  std::istringstream lines(csv.out);
  std::string header;
  std::getline(lines, header);
  EXPECT_EQ(header.rfind("step,time,u_pert,U_pert,delta_pert,alert_pert,u_samp,U_samp,", 0), 0u)
      << header;
  EXPECT_NE(header.find(",u_cons,U_cons,delta_cons,alert_cons,u_fused,U_fused,delta_fused,"
                        "alert_fused,"),
            std::string::npos)
      << header;
  // Every action dimension is a column of its own, every row as wide as the header.
  const auto columns = std::count(header.begin(), header.end(), ',');
  EXPECT_NE(header.find(",a0,"), std::string::npos);
  for (std::string line; std::getline(lines, line);)
    ASSERT_EQ(std::count(line.begin(), line.end(), ','), columns) << line;
}

TEST_F(Cli, TimeFiltersTakeDurationsAndIso) {
  // The fixture's episodes end about now: a week back holds them all, the future none.
  const Outcome week = qualm("query episodes " + db() + " --since 7d --format json");
  ASSERT_EQ(week.code, 0) << week.err;
  EXPECT_EQ(nlohmann::json::parse(week.out).size(), 8u);
  const Outcome future = qualm("query episodes " + db() + " --since 2200-01-01 --format json");
  ASSERT_EQ(future.code, 0) << future.err;
  EXPECT_TRUE(nlohmann::json::parse(future.out).empty());
  for (const char* method : {"perturbation", "sampling", "consistency", "fused"}) {
    const Outcome by_method =
        qualm("query alerts " + db() + " --method " + method + " --format json");
    ASSERT_EQ(by_method.code, 0) << by_method.err;
    for (const auto& a : nlohmann::json::parse(by_method.out)) EXPECT_EQ(a["method"], method);
  }
  EXPECT_EQ(qualm("query alerts " + db() + " --method dropout").code, 2);
  const Outcome alerts =
      qualm("query alerts " + db() + " --robot robot-1 --since 7d --format json");
  ASSERT_EQ(alerts.code, 0) << alerts.err;
  for (const auto& a : nlohmann::json::parse(alerts.out)) EXPECT_EQ(a["robot_id"], "robot-1");
}

TEST_F(Cli, StatsSaySpanRobotsOutcomesAndSizes) {
  const Outcome r = qualm("query stats " + db());
  ASSERT_EQ(r.code, 0) << r.err;
  for (const char* key : {"duration:", "start:", "end:", "robots:", "episodes:", "size:", "MiB"})
    EXPECT_NE(r.out.find(key), std::string::npos) << key << "\n" << r.out;
  EXPECT_NE(r.out.find("robot-1 (4)"), std::string::npos) << r.out;
}

// eval_runs is keyed by run id (the --out directory's name): a second run of that name
// with other settings is refused before it rolls anything out, unless --replace or
// --run-id; the same run stored again (resumed) is not a clash.
TEST_F(Cli, EvalRunRefusesToOverwriteAnotherStoredRun) {
  const std::string db = "--db '" + (dir_ / "eval.db").string() + "'";
  const std::string run = "eval run --suites goal --episodes 1 --quiet " + db;
  const std::string first = (dir_ / "one" / "nightly").string();
  const std::string second = (dir_ / "two" / "nightly").string();
  ASSERT_EQ(qualm(run + " --out '" + first + "'").code, 0);
  EXPECT_EQ(qualm(run + " --out '" + first + "'").code, 0);  // resumed: the same run
  const Outcome clash = qualm(run + " --K 3 --out '" + second + "'");
  EXPECT_EQ(clash.code, 2) << clash.err;
  EXPECT_NE(clash.err.find("run 'nightly' is in"), std::string::npos) << clash.err;
  EXPECT_FALSE(fs::exists(fs::path(second) / "episodes.jsonl")) << "refused before the rollouts";
  EXPECT_EQ(qualm(run + " --K 3 --out '" + second + "' --run-id nightly-k3").code, 0);
  EXPECT_EQ(qualm(run + " --K 3 --out '" + second + "' --replace").code, 0);
}

TEST_F(Cli, CompletionScriptIsValidBashAndKnowsTheFlags) {
  const Outcome r = qualm("completion bash");
  ASSERT_EQ(r.code, 0) << r.err;
  EXPECT_NE(r.out.find("complete -o filenames -F _qualm qualm"), std::string::npos);
  EXPECT_NE(r.out.find("--since"), std::string::npos);
  const fs::path script = dir_ / "completion.bash";
  std::ofstream(script) << r.out;
  // bash -n parses without running; then complete "qualm query ep" as bash would.
  EXPECT_EQ(std::system(("bash -n '" + script.string() + "'").c_str()), 0);
  const std::string probe = "bash -c 'source \"" + script.string() +
                            "\"; COMP_WORDS=(qualm query ep); COMP_CWORD=2; _qualm; "
                            "echo \"${COMPREPLY[*]}\"'";
  std::FILE* pipe = popen(probe.c_str(), "r");
  ASSERT_NE(pipe, nullptr);
  char line[256] = {};
  ASSERT_NE(std::fgets(line, sizeof line, pipe), nullptr);
  pclose(pipe);
  EXPECT_STREQ(line, "episodes episode\n");
}

}  // namespace
