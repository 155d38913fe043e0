// `qualm eval run --shard I/N` and `qualm eval merge` end to end, through the built binary:
// one small evaluation (3 suites x 2 episodes, K = 2, one extra sigma, the deployed model)
// run once whole and once as 3 shards, the shards merged, and the merged run directory
// compared with the whole run's; then the refusals (a bad --shard, a shard of another run
// or of another split, a missing, duplicate or unfinished shard).
//
// results.json, episodes.csv and run.json are compared byte for byte, not field by field:
// both runs are made by this one binary on this machine, every query on one model thread
// (the eval workers' use_one_thread_per_query), so each episode's floats are identical
// whichever process or thread rolled it out, and results.json is a function of the
// outcomes in spec order written with nlohmann's sorted keys and round-trip doubles. Byte
// equality also catches what field equality on a tolerance would forgive: episodes in
// another order (the bootstrap resamples by position), a lost or doubled episode, a
// setting written differently. The one field that legitimately differs is an episode's
// wall time ("seconds" in episodes.jsonl), so that file is compared line by line without it.
#include <gtest/gtest.h>
#include <nlohmann/json.hpp>

#include <sys/wait.h>
#include <unistd.h>

#include <array>
#include <cstdio>
#include <filesystem>
#include <fstream>
#include <sstream>
#include <string>
#include <vector>

namespace {

namespace fs = std::filesystem;

struct Outcome {
  int code = -1;
  std::string out, err;
};

// `args` is pasted into a shell command: the tests pass only literal, quoted words.
Outcome qualm(const std::string& args) {
  const fs::path err =
      fs::temp_directory_path() / ("qualm-eval-shard-test-" + std::to_string(getpid()));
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

std::string slurp(const fs::path& path) {
  std::ifstream in(path, std::ios::binary);
  std::ostringstream s;
  s << in.rdbuf();
  return s.str();
}

// episodes.jsonl's lines as JSON, without the episode's wall time.
std::vector<nlohmann::json> episodes_without_time(const fs::path& dir) {
  std::vector<nlohmann::json> out;
  std::ifstream in(dir / "episodes.jsonl");
  for (std::string line; std::getline(in, line);) {
    auto j = nlohmann::json::parse(line);
    j.erase("seconds");
    out.push_back(std::move(j));
  }
  return out;
}

// Appended, not `"'" + p.string() + "'"`: GCC 12 warns falsely on a short literal plus a
// string (-Wrestrict, PR 105329).
std::string quoted(const fs::path& p) {
  std::string q(1, '\'');
  q += p.string();
  q += '\'';
  return q;
}

class EvalShard : public testing::Test {
 protected:
  // The evaluation: 6 episodes in 3 suites (goal-pos and spatial-env have failures),
  // interleaved over the shards: indices 0, 3 / 1, 4 / 2, 5.
  static inline const std::string kSettings =
      "eval run --suites goal,goal-pos,spatial-env --episodes 2 --sigmas 0.5 --quiet";
  static inline const std::string kRun = kSettings + " --K 2";

  static void SetUpTestSuite() {
    dir_ = fs::temp_directory_path() / ("qualm-eval-shard-" + std::to_string(getpid()));
    fs::remove_all(dir_);
    fs::create_directories(dir_);
    // Whole, on one thread: episodes.jsonl in spec order as it is written.
    const Outcome whole = qualm(kRun + " --threads 1 --out " + quoted(dir_ / "whole"));
    if (whole.code != 0) setup_error_ = "the whole run: " + whole.err;
    // Shards on two threads each: a shard may finish its episodes out of order.
    for (int i = 0; i < 3; ++i) {
      const Outcome s = qualm(kRun + " --threads 2 --shard " + std::to_string(i) + "/3 --out " +
                              quoted(shard(i)));
      if (s.code != 0) setup_error_ += "shard " + std::to_string(i) + ": " + s.err;
    }
  }
  static void TearDownTestSuite() { fs::remove_all(dir_); }

  static fs::path shard(int i) { return dir_ / ("shard-" + std::to_string(i)); }
  static Outcome merge(const fs::path& out, const std::vector<fs::path>& shards) {
    std::string args = "eval merge --quiet --out " + quoted(out);
    for (const auto& s : shards) (args += ' ') += quoted(s);
    return qualm(args);
  }

  static inline fs::path dir_;
  static inline std::string setup_error_;
};

// No run needed: every refusal comes before the rollouts.
TEST(EvalShardFlag, ShardFlagIsValidated) {
  const fs::path out =
      fs::temp_directory_path() / ("qualm-eval-shard-never-" + std::to_string(getpid()));
  struct Case {
    std::string shard, message;
  };
  for (const Case& c : std::vector<Case>{{"3/3", "qualm: --shard 3/3: the shard index is 0-based"},
                                         {"x/0", "qualm: --shard x/0: expected I/N"},
                                         {"1/0", "the shard count N must be at least 1"},
                                         {"-1/3", "non-negative integers"},
                                         {"2", "expected I/N"}}) {
    const Outcome r = qualm("eval run --episodes 1 --shard '" + c.shard + "' --out " + quoted(out));
    EXPECT_EQ(r.code, 2) << c.shard << ": " << r.err;
    EXPECT_NE(r.err.find(c.message), std::string::npos) << c.shard << ": " << r.err;
  }
  // A shard is not a run the database can keep.
  const Outcome db = qualm("eval run --episodes 1 --shard 0/3 --db " + quoted(out / "x.db") +
                           " --out " + quoted(out));
  EXPECT_EQ(db.code, 2) << db.err;
  EXPECT_NE(db.err.find("qualm eval merge --db"), std::string::npos) << db.err;
  EXPECT_FALSE(fs::exists(out)) << "refused before anything was written";
}

TEST_F(EvalShard, ThreeShardsMergeIntoTheWholeRun) {
  ASSERT_TRUE(setup_error_.empty()) << setup_error_;
  const fs::path whole = dir_ / "whole", merged = dir_ / "merged";
  // Each shard holds its slice and says which it is.
  for (int i = 0; i < 3; ++i) {
    EXPECT_EQ(episodes_without_time(shard(i)).size(), 2u);
    const auto config = nlohmann::json::parse(slurp(shard(i) / "run.json"));
    EXPECT_EQ(config["shard"], (nlohmann::json{{"index", i}, {"count", 3}}));
  }
  // Given out of order: merge orders them by index.
  const Outcome m = merge(merged, {shard(2), shard(0), shard(1)});
  ASSERT_EQ(m.code, 0) << m.err;
  EXPECT_NE(m.err.find("merged 3 shards, 6 episodes"), std::string::npos) << m.err;
  EXPECT_NE(m.out.find("Table I"), std::string::npos) << "the report, as eval run prints it";

  EXPECT_EQ(slurp(merged / "results.json"), slurp(whole / "results.json"));
  EXPECT_EQ(slurp(merged / "episodes.csv"), slurp(whole / "episodes.csv"));
  EXPECT_EQ(slurp(merged / "run.json"), slurp(whole / "run.json")) << "no shard left in it";
  const auto a = episodes_without_time(merged), b = episodes_without_time(whole);
  ASSERT_EQ(a.size(), 6u);
  ASSERT_EQ(a.size(), b.size());
  for (std::size_t i = 0; i < a.size(); ++i) EXPECT_EQ(a[i], b[i]) << "episode " << i;

  // What `eval report` makes of the merged run is what it makes of the whole one.
  ASSERT_EQ(
      qualm("eval report " + quoted(merged) + " --out " + quoted(dir_ / "report-merged")).code, 0);
  ASSERT_EQ(qualm("eval report " + quoted(whole) + " --out " + quoted(dir_ / "report-whole")).code,
            0);
  EXPECT_EQ(slurp(dir_ / "report-merged" / "results.json"),
            slurp(dir_ / "report-whole" / "results.json"));

  // The merged directory is the whole run's: resuming it with the whole run's command
  // finds every episode done (a run.json of other settings would be refused).
  const Outcome resumed = qualm(kRun + " --out " + quoted(merged));
  EXPECT_EQ(resumed.code, 0) << resumed.err;
  EXPECT_EQ(episodes_without_time(merged).size(), 6u);
}

TEST_F(EvalShard, MergeRefusesShardsThatAreNotOneWholeRun) {
  ASSERT_TRUE(setup_error_.empty()) << setup_error_;
  const fs::path out = dir_ / "refused";
  auto refused = [&](const std::vector<fs::path>& shards, const std::string& message) {
    const Outcome r = merge(out, shards);
    EXPECT_EQ(r.code, 2) << r.err;
    EXPECT_NE(r.err.find(message), std::string::npos) << r.err;
    EXPECT_FALSE(fs::exists(out)) << message;
  };
  // Shard 1 of the same suites at another K: a different run.
  const fs::path k3 = dir_ / "shard-1-K3";
  ASSERT_EQ(qualm(kSettings + " --K 3 --threads 2 --shard 1/3 --out " + quoted(k3)).code, 0);
  refused({shard(0), k3, shard(2)}, "the shards are not of one run: 'K' is 2 in " +
                                        shard(0).string() + " but 3 in " + k3.string());
  // The same settings split four ways.
  const fs::path quarter = dir_ / "shard-1-of-4";
  ASSERT_EQ(qualm(kRun + " --threads 2 --shard 1/4 --out " + quoted(quarter)).code, 0);
  refused({shard(0), quarter, shard(2)}, "the shards split the run differently");
  refused({shard(0), shard(2)}, "missing shard 1/3 of the run (given 2 of 3)");
  refused({shard(0)}, "missing shards 1/3, 2/3");
  // The same shard twice, once under another name.
  const fs::path copy = dir_ / "shard-1-copy";
  fs::copy(shard(1), copy, fs::copy_options::recursive);
  refused({shard(0), shard(1), copy, shard(2)},
          "shard 1/3 given twice: " + shard(1).string() + " and " + copy.string());
  // A shard killed after its first episode.
  const fs::path unfinished = dir_ / "shard-1-unfinished";
  fs::create_directories(unfinished);
  fs::copy_file(shard(1) / "run.json", unfinished / "run.json");
  std::string first_line;
  std::getline(std::ifstream(shard(1) / "episodes.jsonl"), first_line);
  std::ofstream(unfinished / "episodes.jsonl") << first_line << "\n{\"truncat";
  refused({shard(0), unfinished, shard(2)},
          "shard 1/3 (" + unfinished.string() + ") is incomplete: 1 of its 2 episodes");
  // A whole run is no shard.
  refused({dir_ / "whole"}, "is not a shard");
  // A shard resumed as another shard.
  const Outcome other = qualm(kRun + " --shard 2/3 --out " + quoted(shard(1)));
  EXPECT_EQ(other.code, 2) << other.err;
  EXPECT_NE(other.err.find("'shard.index' is 1 there, 2 here"), std::string::npos) << other.err;
}

}  // namespace
