// Storage ingest: rows/s through storage::EpisodeWriter (the storage service's path:
// queue, writer thread, batched idempotent INSERT OR IGNORE, summaries) next to a plain
// sqlite3 loop inserting the same step rows in one transaction with a prepared
// statement, measured in the same run.
//
//   bench_storage [--episodes 200] [--queries 130]
#include "storage/writer.hpp"

#include <sqlite3.h>
#include <CLI/CLI.hpp>

#include <unistd.h>
#include <chrono>
#include <cstdio>
#include <filesystem>

namespace {

std::vector<qualm::storage::Record> make_records(int episodes, int queries) {
  std::vector<qualm::storage::Record> out;
  for (int e = 0; e < episodes; ++e) {
    const std::string id = "bench-" + std::to_string(e);
    out.push_back(qualm::storage::EpisodeStartRecord{id, "robot-1", "goal", "env", e % 7,
                                                     std::uint64_t(e),
                                                     "put the red cube on the plate", 300, "m", 1});
    for (int q = 0; q < queries; ++q) {
      qualm::storage::StepRecord s;
      s.episode_id = id;
      s.robot_id = "robot-1";
      s.step = 4 * q;
      s.query = q;
      s.perturbation = {true, 0.01 * q, 0.01 * q, 0.01 * q, 0.5, false};
      s.sampling = {true, 0.02 * q, 0.02 * q, 0.02 * q, 0.5, false};
      out.push_back(s);
    }
    out.push_back(qualm::storage::EpisodeEndRecord{id, "robot-1", "success", 4 * queries, "", 2});
  }
  return out;
}

double plain_loop(const std::string& path, const std::vector<qualm::storage::Record>& records) {
  sqlite3* db = nullptr;
  sqlite3_open(path.c_str(), &db);
  sqlite3_exec(
      db,
      "PRAGMA journal_mode=WAL; PRAGMA synchronous=NORMAL;"
      "CREATE TABLE steps (episode_id TEXT, step INTEGER, query INTEGER, stamp_ns INTEGER, "
      "u_p REAL, w_p REAL, m_p REAL, t_p REAL, a_p INTEGER, valid INTEGER, u_s REAL, w_s REAL, "
      "m_s REAL, t_s REAL, a_s INTEGER, PRIMARY KEY (episode_id, step)) WITHOUT ROWID",
      nullptr, nullptr, nullptr);
  sqlite3_stmt* st = nullptr;
  sqlite3_prepare_v2(
      db,
      "INSERT INTO steps (episode_id, step, query, stamp_ns, u_perturbation, "
      "window_perturbation, max_perturbation, threshold_perturbation, alert_perturbation, "
      "sampling_valid, u_sampling, window_sampling, max_sampling, threshold_sampling, "
      "alert_sampling) VALUES (?1,?2,?3,?4,?5,?6,?7,?8,?9,?10,?11,?12,?13,?14,?15)",
      -1, &st, nullptr);
  const auto t0 = std::chrono::steady_clock::now();
  sqlite3_exec(db, "BEGIN", nullptr, nullptr, nullptr);
  for (const auto& r : records) {
    const auto* s = std::get_if<qualm::storage::StepRecord>(&r);
    if (!s) continue;
    sqlite3_bind_text(st, 1, s->episode_id.c_str(), int(s->episode_id.size()), SQLITE_TRANSIENT);
    sqlite3_bind_int64(st, 2, s->step);
    sqlite3_bind_int64(st, 3, s->query);
    sqlite3_bind_int64(st, 4, std::int64_t(s->stamp_ns));
    sqlite3_bind_double(st, 5, s->perturbation.chunk);
    sqlite3_bind_double(st, 6, s->perturbation.window);
    sqlite3_bind_double(st, 7, s->perturbation.running_max);
    sqlite3_bind_double(st, 8, s->perturbation.threshold);
    sqlite3_bind_int64(st, 9, s->perturbation.alert);
    sqlite3_bind_int64(st, 10, 1);
    sqlite3_bind_double(st, 11, s->sampling.chunk);
    sqlite3_bind_double(st, 12, s->sampling.window);
    sqlite3_bind_double(st, 13, s->sampling.running_max);
    sqlite3_bind_double(st, 14, s->sampling.threshold);
    sqlite3_bind_int64(st, 15, s->sampling.alert);
    sqlite3_step(st);
    sqlite3_reset(st);
  }
  sqlite3_exec(db, "COMMIT", nullptr, nullptr, nullptr);
  const double s = std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count();
  sqlite3_finalize(st);
  sqlite3_close(db);
  return s;
}

}  // namespace

int main(int argc, char** argv) {
  CLI::App app{"Storage ingest rows/s: EpisodeWriter against a plain sqlite3 insert loop"};
  int episodes = 200, queries = 130;
  app.add_option("--episodes", episodes, "episodes")->capture_default_str();
  app.add_option("--queries", queries, "step rows per episode")->capture_default_str();
  CLI11_PARSE(app, argc, argv);
  const auto dir = std::filesystem::temp_directory_path() /
                   ("qualm-bench-storage-" + std::to_string(::getpid()));
  std::filesystem::create_directories(dir);
  const auto records = make_records(episodes, queries);
  const double rows = double(episodes) * queries;

  const double plain_s = plain_loop((dir / "plain.db").string(), records);
  auto writer = qualm::storage::EpisodeWriter::open((dir / "qualm.db").string());
  if (!writer.ok()) {
    std::fprintf(stderr, "%s\n", writer.status().message().c_str());
    return 1;
  }
  const auto t0 = std::chrono::steady_clock::now();
  for (const auto& r : records) writer.value()->put(r);
  const auto status = writer.value()->flush();
  const double qualm_s =
      std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count();
  const auto stats = writer.value()->stats();
  writer.value().reset();
  std::filesystem::remove_all(dir);
  if (!status.ok()) {
    std::fprintf(stderr, "%s\n", status.message().c_str());
    return 1;
  }
  std::printf(
      "%d episodes x %d step rows (+ start/end and per-episode summaries for EpisodeWriter)\n",
      episodes, queries);
  std::printf("%-34s %10.0f rows/s  (%.3f s)\n", "plain sqlite3 loop, one transaction",
              rows / plain_s, plain_s);
  std::printf("%-34s %10.0f rows/s  (%.3f s, %llu batches)\n", "qualm EpisodeWriter",
              rows / qualm_s, qualm_s, (unsigned long long)stats.batches);
  std::printf("ratio EpisodeWriter / plain: %.2f (goal >= 0.5; goal >= 100000 rows/s)\n",
              plain_s / qualm_s);
  return 0;
}
