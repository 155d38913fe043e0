// Tests of qualm::storage: schema and migrations, idempotent batched writes, episode
// summaries equal to qualm::uq on the stored steps, read-only queries with filters,
// and clear errors for corrupt or foreign files.
#include "storage/query.hpp"
#include "storage/writer.hpp"
#include "uq/uncertainty.hpp"

#include <gtest/gtest.h>
#include <sqlite3.h>

#include <algorithm>
#include <cmath>
#include <filesystem>
#include <fstream>
#include <map>
#include <random>

namespace qualm::storage {
namespace {

class StorageTest : public ::testing::Test {
 protected:
  void SetUp() override {
    dir_ = std::filesystem::temp_directory_path() /
           ("qualm-storage-" + std::to_string(::getpid()) + "-" +
            ::testing::UnitTest::GetInstance()->current_test_info()->name());
    std::filesystem::remove_all(dir_);
    std::filesystem::create_directories(dir_);
    path_ = (dir_ / "episodes.db").string();
  }
  void TearDown() override { std::filesystem::remove_all(dir_); }

  std::filesystem::path dir_;
  std::string path_;
};

// A recorded episode: start, `queries` steps with chunks and observations, an optional
// alert, and an end.
std::vector<Record> episode_records(const std::string& robot, const std::string& id, int queries,
                                    const std::string& outcome, std::uint64_t t0,
                                    std::mt19937_64& rng, bool alert = false) {
  std::uniform_real_distribution<double> u01(0.0, 1.0);
  std::vector<Record> out;
  out.push_back(
      EpisodeStartRecord{id, robot, "goal", "env", 2, 7, "open the drawer", 300, "m1", t0});
  uq::WindowedScore wp(5), ws(5);
  double mp = -INFINITY, ms = -INFINITY;
  for (int q = 0; q < queries; ++q) {
    StepRecord s;
    s.episode_id = id;
    s.robot_id = robot;
    s.step = 4 * q;
    s.query = q;
    s.stamp_ns = t0 + std::uint64_t(q) * 200000000ull;
    s.perturbation.chunk = u01(rng);
    s.perturbation.window = wp.push(s.perturbation.chunk);
    mp = std::max(mp, s.perturbation.window);
    s.perturbation.running_max = mp;
    s.perturbation.threshold = INFINITY;
    s.sampling.chunk = 0.1 * u01(rng);
    s.sampling.window = ws.push(s.sampling.chunk);
    ms = std::max(ms, s.sampling.window);
    s.sampling.running_max = ms;
    s.sampling.threshold = INFINITY;
    out.push_back(s);
    ChunkRecord c;
    c.episode_id = id;
    c.robot_id = robot;
    c.step = s.step;
    c.model_id = "m1";
    c.head = "flow";
    c.horizon = 8;
    c.action_dim = 7;
    c.samples = 2;
    c.sigma = 0.25;
    c.nominal.assign(56, float(q));
    c.perturbed.assign(112, 0.5f);
    c.build_isa = "x86-64-v3 avx2+fma";
    c.cpu_model = "Test CPU";
    c.model_threads = 2;
    out.push_back(c);
    ObservationRecord o;
    o.episode_id = id;
    o.robot_id = robot;
    o.step = s.step;
    o.proprio.assign(8, 0.1f);
    o.frames.push_back({"agentview", 2, 2, {1, 2, 3, 4}});
    out.push_back(o);
  }
  if (alert) out.push_back(AlertRecord{id, robot, "perturbation", 8, 0.9, 0.5, 0.1, t0 + 1});
  out.push_back(EpisodeEndRecord{id, robot, outcome, 4 * queries, "", t0 + 100});
  return out;
}

TEST_F(StorageTest, CreatesSchemaAndReopens) {
  {
    auto w = EpisodeWriter::open(path_);
    ASSERT_TRUE(w.ok()) << w.status().message();
  }
  auto db = Database::open(path_, OpenMode::kReadOnly);
  ASSERT_TRUE(db.ok()) << db.status().message();
  EXPECT_EQ(db.value()->schema_version(), kSchemaVersion);
  auto again = EpisodeWriter::open(path_);
  EXPECT_TRUE(again.ok());
}

TEST_F(StorageTest, RedeliveryChangesNothing) {
  std::mt19937_64 rng(1);
  const auto records = episode_records("r1", "e1", 10, "success", 1000, rng, true);
  auto w = EpisodeWriter::open(path_);
  ASSERT_TRUE(w.ok());
  for (const auto& r : records) w.value()->put(r);
  ASSERT_TRUE(w.value()->flush().ok());
  const auto first = w.value()->stats();
  EXPECT_EQ(first.duplicates, 0u);
  for (const auto& r : records) w.value()->put(r);  // every sample delivered again
  ASSERT_TRUE(w.value()->flush().ok());
  const auto second = w.value()->stats();
  EXPECT_EQ(second.written, first.written);
  EXPECT_EQ(second.duplicates, records.size());

  auto reader = EpisodeReader::open(path_);
  ASSERT_TRUE(reader.ok());
  auto stats = reader.value()->stats();
  ASSERT_TRUE(stats.ok());
  EXPECT_EQ(stats->episodes, 1);
  EXPECT_EQ(stats->steps, 10);
  EXPECT_EQ(stats->chunks, 10);
  EXPECT_EQ(stats->frames, 10);
  EXPECT_EQ(stats->alerts, 1);
}

TEST_F(StorageTest, EpisodesAndModelsCarryThePolicysBuild) {
  // What a replay needs to know whether the stored floats can be reproduced exactly.
  std::mt19937_64 rng(9);
  auto records = episode_records("r1", "e1", 3, "success", 1000, rng);
  // The first chunk may overtake the episode's start: the build still reaches the episode.
  std::rotate(records.begin(), records.begin() + 2, records.begin() + 3);
  auto w = EpisodeWriter::open(path_);
  ASSERT_TRUE(w.ok());
  for (const auto& r : records) w.value()->put(r);
  ASSERT_TRUE(w.value()->flush().ok());
  auto db = Database::open(path_, OpenMode::kReadOnly);
  ASSERT_TRUE(db.ok());
  auto e = db.value()->prepare(
      "SELECT build_isa, cpu_model, model_threads FROM episodes WHERE episode_id = 'e1'");
  ASSERT_TRUE(e.step());
  EXPECT_EQ(e.text(0), "x86-64-v3 avx2+fma");
  EXPECT_EQ(e.text(1), "Test CPU");
  EXPECT_EQ(e.int64(2), 2);
  auto m = db.value()->prepare("SELECT build_isa, cpu_model FROM models WHERE model_id = 'm1'");
  ASSERT_TRUE(m.step());
  EXPECT_EQ(m.text(0), "x86-64-v3 avx2+fma");
  EXPECT_EQ(m.text(1), "Test CPU");
}

TEST_F(StorageTest, SummaryEqualsUqOnStoredSteps) {
  std::mt19937_64 rng(2);
  auto records = episode_records("r1", "e1", 60, "failure", 1000, rng);
  // Put the end first: the summary must still be right once the steps land.
  std::rotate(records.rbegin(), records.rbegin() + 1, records.rend());
  {
    auto w = EpisodeWriter::open(path_, {.max_batch = 16});
    ASSERT_TRUE(w.ok());
    for (const auto& r : records) w.value()->put(r);
    ASSERT_TRUE(w.value()->flush().ok());
  }
  std::vector<double> windows;
  std::vector<int> steps;
  for (const auto& r : records) {
    if (const auto* s = std::get_if<StepRecord>(&r)) {
      windows.push_back(s->perturbation.window);
      steps.push_back(s->step);
    }
  }
  auto reader = EpisodeReader::open(path_);
  ASSERT_TRUE(reader.ok());
  auto d = reader.value()->episode("e1");
  ASSERT_TRUE(d.ok()) << d.status().message();
  EXPECT_EQ(d->episode.outcome, "failure");
  EXPECT_EQ(d->episode.suite, "goal");
  EXPECT_EQ(d->episode.queries, 60);
  EXPECT_EQ(d->episode.missing_queries, 0);
  EXPECT_DOUBLE_EQ(d->episode.score_perturbation, uq::episode_score(windows));
  EXPECT_DOUBLE_EQ(d->episode.early_perturbation, uq::early_episode_score(windows, steps, 300));
  ASSERT_EQ(d->steps.size(), 60u);
  EXPECT_EQ(d->steps[3].nominal, std::vector<float>(56, 3.f));
  EXPECT_TRUE(std::isnan(d->steps[0].threshold_perturbation));  // uncalibrated: NULL
  EXPECT_EQ(d->frame_steps.size(), 60u);
  EXPECT_EQ(d->cameras, std::vector<std::string>{"agentview"});
  auto png = reader.value()->frame("e1", 4, "agentview");
  ASSERT_TRUE(png.ok());
  EXPECT_EQ(png.value(), (std::vector<std::uint8_t>{1, 2, 3, 4}));
  EXPECT_FALSE(reader.value()->frame("e1", 5, "agentview").ok());
  EXPECT_FALSE(reader.value()->episode("nope").ok());
}

TEST_F(StorageTest, ConsistencyAndFusedScoresAreStoredReadAndSummarised) {
  std::mt19937_64 rng(5);
  auto records = episode_records("r1", "e1", 12, "failure", 1000, rng);
  // Consistency is not scored at query 5 (a gap), fused at every query.
  std::vector<double> consistency, fused;
  std::vector<int> consistency_steps, fused_steps;
  for (auto& r : records) {
    auto* s = std::get_if<StepRecord>(&r);
    if (!s) continue;
    s->consistency = {.valid = s->query != 5,
                      .chunk = 0.01 * s->query,
                      .window = 0.02 * s->query,
                      .running_max = 0.02 * s->query,
                      .threshold = 0.2,
                      .alert = s->query > 10};
    s->fused = {.valid = true,
                .chunk = 0.3 * s->query,
                .window = 0.3 * s->query,
                .running_max = 0.3 * s->query,
                .threshold = -std::log(0.1),
                .alert = 0.3 * s->query > -std::log(0.1)};
    if (s->consistency.valid) {
      consistency.push_back(s->consistency.window);
      consistency_steps.push_back(s->step);
    }
    fused.push_back(s->fused.window);
    fused_steps.push_back(s->step);
  }
  {
    auto w = EpisodeWriter::open(path_);
    ASSERT_TRUE(w.ok());
    for (const auto& r : records) w.value()->put(r);
    ASSERT_TRUE(w.value()->flush().ok());
  }
  auto reader = EpisodeReader::open(path_);
  ASSERT_TRUE(reader.ok());
  auto d = reader.value()->episode("e1");
  ASSERT_TRUE(d.ok()) << d.status().message();
  // The same max over the same stored doubles: exact.
  EXPECT_EQ(d->episode.score_consistency, uq::episode_score(consistency));
  EXPECT_EQ(d->episode.early_consistency,
            uq::early_episode_score(consistency, consistency_steps, 300));
  EXPECT_EQ(d->episode.score_fused, uq::episode_score(fused));
  EXPECT_EQ(d->episode.early_fused, uq::early_episode_score(fused, fused_steps, 300));
  ASSERT_EQ(d->steps.size(), 12u);
  const StepRow& gap = d->steps[5];
  EXPECT_FALSE(gap.consistency_valid);
  EXPECT_TRUE(std::isnan(gap.u_consistency));  // NULL
  EXPECT_TRUE(gap.fused_valid);
  const StepRow& last = d->steps[11];
  EXPECT_TRUE(last.consistency_valid);
  EXPECT_EQ(last.u_consistency, 0.11);
  EXPECT_EQ(last.threshold_consistency, 0.2);
  EXPECT_TRUE(last.alert_consistency);
  EXPECT_EQ(last.max_fused, 0.3 * 11);
  EXPECT_EQ(last.threshold_fused, -std::log(0.1));
  EXPECT_TRUE(last.alert_fused);
  // JSON: null for a method not scored at a step.
  const auto j = to_json(d.value());
  EXPECT_TRUE(j["steps"][5]["consistency"].is_null());
  EXPECT_EQ(j["steps"][11]["fused"]["max"], 0.3 * 11);
  EXPECT_EQ(j["episode"]["score_fused"], uq::episode_score(fused));
  // Filters and sorting take the new scores.
  EpisodeFilter f;
  f.score_method = "fused";
  f.min_score = 3.0;
  f.sort = "score_fused";
  auto rows = reader.value()->episodes(f);
  ASSERT_TRUE(rows.ok()) << rows.status().message();
  EXPECT_EQ(rows->size(), 1u);
  f.score_method = "dropout";
  EXPECT_FALSE(reader.value()->episodes(f).ok());
}

TEST_F(StorageTest, MigrationFrom3To4KeepsTheRowsWithNullForTheNewColumns) {
  // A version 3 database: this build's schema without the columns migration 3 -> 4 adds
  // (it only adds columns), holding an episode.
  std::mt19937_64 rng(6);
  {
    auto w = EpisodeWriter::open(path_);
    ASSERT_TRUE(w.ok());
    auto records = episode_records("r1", "e1", 6, "success", 1000, rng, true);
    for (auto& r : records) {
      if (auto* s = std::get_if<StepRecord>(&r)) s->fused = {.valid = true, .window = 9.0};
      w.value()->put(r);
    }
    ASSERT_TRUE(w.value()->flush().ok());
  }
  {
    sqlite3* db = nullptr;
    ASSERT_EQ(sqlite3_open(path_.c_str(), &db), SQLITE_OK);
    std::string sql;
    for (const char* m : {"consistency", "fused"}) {
      sql += std::string("ALTER TABLE steps DROP COLUMN ") + m + "_valid;";
      for (const char* c : {"u_", "window_", "max_", "threshold_", "alert_"})
        sql += std::string("ALTER TABLE steps DROP COLUMN ") + c + m + ";";
      for (const char* c : {"score_", "early_"})
        sql += std::string("ALTER TABLE episodes DROP COLUMN ") + c + m + ";";
    }
    sql += "PRAGMA user_version = 3;";
    char* error = nullptr;
    ASSERT_EQ(sqlite3_exec(db, sql.c_str(), nullptr, nullptr, &error), SQLITE_OK) << error;
    sqlite3_close(db);
  }
  // Read-only, a version 3 file is refused until opened read-write once.
  auto old = EpisodeReader::open(path_);
  ASSERT_FALSE(old.ok());
  EXPECT_NE(old.status().message().find("older"), std::string::npos) << old.status().message();
  {
    auto w = EpisodeWriter::open(path_);  // migrates
    ASSERT_TRUE(w.ok()) << w.status().message();
  }
  auto reader = EpisodeReader::open(path_);
  ASSERT_TRUE(reader.ok()) << reader.status().message();
  EXPECT_EQ(reader.value()->database().schema_version(), kSchemaVersion);
  auto d = reader.value()->episode("e1");
  ASSERT_TRUE(d.ok()) << d.status().message();
  EXPECT_EQ(d->episode.outcome, "success");
  EXPECT_EQ(d->episode.queries, 6);
  EXPECT_TRUE(d->episode.alerted);
  EXPECT_TRUE(std::isfinite(d->episode.score_perturbation));
  EXPECT_TRUE(std::isnan(d->episode.score_fused));  // NULL: not scored then
  EXPECT_TRUE(std::isnan(d->episode.score_consistency));
  ASSERT_EQ(d->steps.size(), 6u);
  for (const auto& s : d->steps) {
    EXPECT_TRUE(std::isfinite(s.u_perturbation));
    EXPECT_FALSE(s.fused_valid);
    EXPECT_TRUE(std::isnan(s.window_fused));
    EXPECT_FALSE(s.consistency_valid);
    EXPECT_TRUE(std::isnan(s.u_consistency));
  }
  auto nulls = reader.value()->sql(
      "SELECT count(*) FROM steps WHERE u_fused IS NULL AND max_consistency IS NULL");
  ASSERT_TRUE(nulls.ok());
  EXPECT_EQ(nulls->rows[0][0], 6);
}

TEST_F(StorageTest, MissingQueriesAreCounted) {
  std::mt19937_64 rng(3);
  auto records = episode_records("r1", "e1", 10, "success", 1000, rng);
  int dropped = 0;
  std::erase_if(records, [&](const Record& r) {
    const auto* s = std::get_if<StepRecord>(&r);
    return s && (s->query == 3 || s->query == 4) && ++dropped;
  });
  auto w = EpisodeWriter::open(path_);
  for (const auto& r : records) w.value()->put(r);
  ASSERT_TRUE(w.value()->flush().ok());
  auto reader = EpisodeReader::open(path_);
  EXPECT_EQ(reader.value()->episode("e1")->episode.missing_queries, 2);
}

// Steps whose chunk or observation never arrived (storage was down for the stream) are
// counted per episode and in ingest_counters; a late chunk takes its count back, a
// redelivery changes nothing.
TEST_F(StorageTest, StepsWithoutStreamSamplesAreCountedOnceAndUncountedWhenTheyArrive) {
  std::mt19937_64 rng(5);
  auto records = episode_records("r1", "e1", 10, "success", 1000, rng);
  std::vector<Record> late;
  std::erase_if(records, [&](const Record& r) {
    const auto* c = std::get_if<ChunkRecord>(&r);
    const auto* o = std::get_if<ObservationRecord>(&r);
    if (c && (c->step == 8 || c->step == 12 || c->step == 16)) {
      late.push_back(r);
      return true;
    }
    return o && o->step == 20;
  });
  ASSERT_EQ(late.size(), 3u);
  auto w = EpisodeWriter::open(path_);
  ASSERT_TRUE(w.ok());
  const auto counters = [&] {
    std::map<std::string, std::int64_t> m;
    for (const auto& [k, v] : EpisodeReader::open(path_).value()->stats().value().counters)
      m[k] = v;
    return m;
  };
  for (const auto& r : records) w.value()->put(r);
  ASSERT_TRUE(w.value()->flush().ok());
  for (const auto& r : records) w.value()->put(r);  // redelivered after a restart
  ASSERT_TRUE(w.value()->flush().ok());
  {
    const auto row = EpisodeReader::open(path_).value()->episode("e1")->episode;
    EXPECT_EQ(row.missing_chunks, 3);
    EXPECT_EQ(row.missing_observations, 1);
    EXPECT_EQ(counters()["missing_chunks"], 3);
    EXPECT_EQ(counters()["missing_observations"], 1);
  }
  w.value()->put(late[0]);
  ASSERT_TRUE(w.value()->flush().ok());
  EXPECT_EQ(EpisodeReader::open(path_).value()->episode("e1")->episode.missing_chunks, 2);
  EXPECT_EQ(counters()["missing_chunks"], 2);
}

TEST_F(StorageTest, FiltersSortingAndPagination) {
  std::mt19937_64 rng(4);
  {
    auto w = EpisodeWriter::open(path_);
    for (int e = 0; e < 30; ++e) {
      const std::string robot = e % 3 == 0 ? "r1" : "r2";
      const std::string outcome = e % 2 == 0 ? "success" : "failure";
      const std::string id = std::string("e").append(
          std::to_string(100 + e));  // GCC 12 -Wrestrict false positive on "e" + string
      for (const auto& r : episode_records(robot, id, 5, outcome, 1000 + std::uint64_t(e) * 1000,
                                           rng, e % 5 == 0)) {
        w.value()->put(r);
      }
    }
    ASSERT_TRUE(w.value()->flush().ok());
  }
  auto reader = EpisodeReader::open(path_);
  ASSERT_TRUE(reader.ok());
  auto& q = *reader.value();
  EpisodeFilter f;
  f.robot = "r1";
  EXPECT_EQ(q.count_episodes(f).value(), 10);
  f.outcome = "failure";
  for (const auto& row : q.episodes(f).value()) {
    EXPECT_EQ(row.robot_id, "r1");
    EXPECT_EQ(row.outcome, "failure");
  }
  EXPECT_EQ(q.count_episodes(f).value(), 5);
  EpisodeFilter alerted;
  alerted.alerted = true;
  EXPECT_EQ(q.count_episodes(alerted).value(), 6);
  EpisodeFilter scored;
  scored.min_score = 0.5;
  for (const auto& row : q.episodes(scored).value()) EXPECT_GE(row.score_perturbation, 0.5);

  EpisodeFilter page;
  page.sort = "started_ns";
  page.descending = false;
  page.limit = 7;
  page.offset = 7;
  const auto rows = q.episodes(page).value();
  ASSERT_EQ(rows.size(), 7u);
  EXPECT_EQ(rows.front().episode_id, "e107");
  page.sort = "score_perturbation";
  page.descending = true;
  page.offset = 0;
  page.limit = 30;
  const auto by_score = q.episodes(page).value();
  for (std::size_t i = 1; i < by_score.size(); ++i) {
    EXPECT_GE(by_score[i - 1].score_perturbation, by_score[i].score_perturbation);
  }

  EpisodeFilter bad;
  bad.sort = "started_ns; DROP TABLE episodes";
  EXPECT_FALSE(q.episodes(bad).ok());
  bad = {};
  bad.outcome = "exploded";
  EXPECT_FALSE(q.episodes(bad).ok());
  // A value that looks like SQL is just a value.
  EpisodeFilter injection;
  injection.robot = "r1' OR '1'='1";
  EXPECT_EQ(q.count_episodes(injection).value(), 0);
}

TEST_F(StorageTest, SqlIsReadOnly) {
  { auto w = EpisodeWriter::open(path_); }
  auto reader = EpisodeReader::open(path_);
  ASSERT_TRUE(reader.ok());
  auto table =
      reader.value()->sql("SELECT name FROM sqlite_master WHERE type = 'table' ORDER BY name");
  ASSERT_TRUE(table.ok()) << table.status().message();
  EXPECT_EQ(table->columns, std::vector<std::string>{"name"});
  EXPECT_GE(table->rows.size(), 10u);
  EXPECT_FALSE(reader.value()->sql("DELETE FROM episodes").ok());
  EXPECT_FALSE(reader.value()->sql("SELEKT 1").ok());
}

TEST_F(StorageTest, CorruptOrForeignFilesGiveClearErrors) {
  const std::string text = (dir_ / "notes.txt").string();
  std::ofstream(text)
      << "this is not a database, just some text that is long enough to be a header";
  auto a = Database::open(text);
  ASSERT_FALSE(a.ok());
  EXPECT_NE(a.status().message().find("not a database"), std::string::npos) << a.status().message();

  const std::string foreign = (dir_ / "other.db").string();
  sqlite3* db = nullptr;
  sqlite3_open(foreign.c_str(), &db);
  sqlite3_exec(db, "CREATE TABLE t (x)", nullptr, nullptr, nullptr);
  sqlite3_close(db);
  auto b = EpisodeWriter::open(foreign);
  ASSERT_FALSE(b.ok());
  EXPECT_NE(b.status().message().find("not a Qualm episode database"), std::string::npos);

  auto c = EpisodeReader::open((dir_ / "missing.db").string());
  ASSERT_FALSE(c.ok());
  EXPECT_NE(c.status().message().find("no such database"), std::string::npos);

  // A database from a newer Qualm.
  { auto w = EpisodeWriter::open(path_); }
  sqlite3_open(path_.c_str(), &db);
  sqlite3_exec(db, "PRAGMA user_version = 99", nullptr, nullptr, nullptr);
  sqlite3_close(db);
  auto d = EpisodeReader::open(path_);
  ASSERT_FALSE(d.ok());
  EXPECT_NE(d.status().message().find("newer"), std::string::npos);
}

}  // namespace
}  // namespace qualm::storage
