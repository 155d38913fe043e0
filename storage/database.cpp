#include "storage/database.hpp"

#include <sqlite3.h>

#include <unistd.h>

#include <cmath>
#include <cstdio>
#include <cstdlib>
#include <cstring>
#include <filesystem>
#include <limits>
#include <stdexcept>

namespace qualm::storage {

std::string default_database_path() {
  const char* env = std::getenv("QUALM_DB");
  return env && *env ? env : "data/qualm.db";
}

namespace {

// Schema migrations, in order: migrations[i] takes user_version i to i + 1.
// Never edit a released migration; append a new one and bump kSchemaVersion.
const char* const kMigrations[] = {
    // 0 -> 1: the first schema. See docs/storage.md for what each column means.
    R"sql(
CREATE TABLE meta (key TEXT PRIMARY KEY, value TEXT NOT NULL) WITHOUT ROWID;
INSERT INTO meta VALUES ('format', 'qualm-episodes');

CREATE TABLE robots (
  robot_id TEXT PRIMARY KEY,
  first_seen_ns INTEGER NOT NULL,
  last_seen_ns INTEGER NOT NULL
) WITHOUT ROWID;

CREATE TABLE models (
  model_id TEXT PRIMARY KEY,
  head TEXT, horizon INTEGER, action_dim INTEGER, samples INTEGER, sigma REAL,
  first_seen_ns INTEGER NOT NULL
) WITHOUT ROWID;

CREATE TABLE episodes (
  episode_id TEXT PRIMARY KEY,
  robot_id TEXT NOT NULL,
  suite TEXT NOT NULL DEFAULT '', shift TEXT NOT NULL DEFAULT '', task INTEGER, seed INTEGER,
  instruction TEXT, max_steps INTEGER, model_id TEXT,
  started_ns INTEGER, ended_ns INTEGER,
  outcome TEXT NOT NULL DEFAULT 'running',   -- running | success | failure | aborted
  length INTEGER, reason TEXT,
  queries INTEGER NOT NULL DEFAULT 0,         -- stored query steps
  missing_queries INTEGER NOT NULL DEFAULT 0, -- gaps in the query index (lost samples)
  score_perturbation REAL, score_sampling REAL,   -- Eq. 7: max U over the episode
  early_perturbation REAL, early_sampling REAL,   -- the same within the early cut
  alerted INTEGER NOT NULL DEFAULT 0, first_alert_step INTEGER
);
CREATE INDEX episodes_by_robot ON episodes(robot_id, started_ns);
CREATE INDEX episodes_by_suite ON episodes(suite, shift, task);
CREATE INDEX episodes_by_start ON episodes(started_ns);
CREATE INDEX episodes_by_outcome ON episodes(outcome, started_ns);
CREATE INDEX episodes_by_score ON episodes(score_perturbation);

CREATE TABLE steps (
  episode_id TEXT NOT NULL, step INTEGER NOT NULL, query INTEGER, stamp_ns INTEGER,
  u_perturbation REAL, window_perturbation REAL, max_perturbation REAL,
  threshold_perturbation REAL, alert_perturbation INTEGER,
  sampling_valid INTEGER NOT NULL DEFAULT 1,
  u_sampling REAL, window_sampling REAL, max_sampling REAL,
  threshold_sampling REAL, alert_sampling INTEGER,
  PRIMARY KEY (episode_id, step)
) WITHOUT ROWID;

CREATE TABLE chunks (
  episode_id TEXT NOT NULL, step INTEGER NOT NULL,
  model_id TEXT, head TEXT, horizon INTEGER, action_dim INTEGER, samples INTEGER, sigma REAL,
  inference_ms REAL,
  nominal BLOB, perturbed BLOB, sampled BLOB,   -- float32 [H,d], [K,H,d], [K,H,d] or empty
  PRIMARY KEY (episode_id, step)
) WITHOUT ROWID;

CREATE TABLE observations (
  episode_id TEXT NOT NULL, step INTEGER NOT NULL, stamp_ns INTEGER,
  proprio BLOB,                                  -- float32 [8]
  PRIMARY KEY (episode_id, step)
) WITHOUT ROWID;

CREATE TABLE frames (
  episode_id TEXT NOT NULL, step INTEGER NOT NULL, camera TEXT NOT NULL,
  width INTEGER, height INTEGER, png BLOB NOT NULL,
  PRIMARY KEY (episode_id, step, camera)
);

CREATE TABLE alerts (
  episode_id TEXT NOT NULL, method TEXT NOT NULL,
  robot_id TEXT NOT NULL, step INTEGER NOT NULL, score REAL, threshold REAL, alpha REAL,
  stamp_ns INTEGER,
  PRIMARY KEY (episode_id, method)
) WITHOUT ROWID;
CREATE INDEX alerts_by_time ON alerts(stamp_ns);

CREATE TABLE eval_runs (
  run_id TEXT PRIMARY KEY, created_ns INTEGER NOT NULL, command TEXT,
  config TEXT,    -- JSON
  results TEXT    -- JSON: tables, ROC points, sweeps
) WITHOUT ROWID;

CREATE TABLE eval_episodes (
  run_id TEXT NOT NULL, episode_id TEXT NOT NULL, suite TEXT, shift TEXT, task INTEGER,
  seed INTEGER, success INTEGER, length INTEGER, max_steps INTEGER,
  method TEXT NOT NULL, samples INTEGER NOT NULL, sigma REAL NOT NULL,
  score_full REAL, score_early REAL, first_alert_step INTEGER,
  PRIMARY KEY (run_id, episode_id, method, samples, sigma)
) WITHOUT ROWID;

CREATE TABLE replay_reports (
  report_id TEXT PRIMARY KEY, created_ns INTEGER NOT NULL,
  config TEXT, report TEXT   -- JSON
) WITHOUT ROWID;

CREATE TABLE ingest_counters (
  name TEXT PRIMARY KEY, value INTEGER NOT NULL
) WITHOUT ROWID;
)sql",
    // 1 -> 2: per-episode counts of query steps whose stream samples (PolicyOutput chunk,
    // Observation) never reached the database, e.g. while the storage service was down:
    // steps come from transient-local Uncertainty and are recovered after a restart,
    // stream samples are volatile and are not. The fleet totals go to ingest_counters.
    R"sql(
ALTER TABLE episodes ADD COLUMN missing_chunks INTEGER NOT NULL DEFAULT 0;
ALTER TABLE episodes ADD COLUMN missing_observations INTEGER NOT NULL DEFAULT 0;
UPDATE episodes SET
  missing_chunks = (SELECT count(*) FROM steps s WHERE s.episode_id = episodes.episode_id
    AND NOT EXISTS (SELECT 1 FROM chunks c WHERE c.episode_id = s.episode_id AND c.step = s.step)),
  missing_observations = (SELECT count(*) FROM steps s WHERE s.episode_id = episodes.episode_id
    AND NOT EXISTS (SELECT 1 FROM observations o
                    WHERE o.episode_id = s.episode_id AND o.step = s.step));
INSERT INTO ingest_counters SELECT 'missing_chunks', coalesce(sum(missing_chunks), 0) FROM episodes
  WHERE true ON CONFLICT(name) DO UPDATE SET value = excluded.value;
INSERT INTO ingest_counters SELECT 'missing_observations', coalesce(sum(missing_observations), 0)
  FROM episodes WHERE true ON CONFLICT(name) DO UPDATE SET value = excluded.value;
)sql",
    // 2 -> 3: the policy's build with every chunk (model/build_info.hpp): floats are
    // bit-identical only for the same instruction set and thread count, so a replay must
    // know what it is comparing against. Older rows keep NULL (unknown).
    R"sql(
ALTER TABLE models ADD COLUMN build_isa TEXT;
ALTER TABLE models ADD COLUMN cpu_model TEXT;
ALTER TABLE chunks ADD COLUMN build_isa TEXT;
ALTER TABLE chunks ADD COLUMN cpu_model TEXT;
ALTER TABLE chunks ADD COLUMN model_threads INTEGER;
ALTER TABLE episodes ADD COLUMN build_isa TEXT;
ALTER TABLE episodes ADD COLUMN cpu_model TEXT;
ALTER TABLE episodes ADD COLUMN model_threads INTEGER;
)sql",
    // 3 -> 4: the consistency and fused detectors (uq/uncertainty.hpp, uq/fusion.hpp),
    // per query and per episode, beside perturbation and sampling. Older rows keep NULL
    // (not scored) and valid 0.
    R"sql(
ALTER TABLE steps ADD COLUMN consistency_valid INTEGER NOT NULL DEFAULT 0;
ALTER TABLE steps ADD COLUMN u_consistency REAL;
ALTER TABLE steps ADD COLUMN window_consistency REAL;
ALTER TABLE steps ADD COLUMN max_consistency REAL;
ALTER TABLE steps ADD COLUMN threshold_consistency REAL;
ALTER TABLE steps ADD COLUMN alert_consistency INTEGER;
ALTER TABLE steps ADD COLUMN fused_valid INTEGER NOT NULL DEFAULT 0;
ALTER TABLE steps ADD COLUMN u_fused REAL;
ALTER TABLE steps ADD COLUMN window_fused REAL;
ALTER TABLE steps ADD COLUMN max_fused REAL;
ALTER TABLE steps ADD COLUMN threshold_fused REAL;
ALTER TABLE steps ADD COLUMN alert_fused INTEGER;
ALTER TABLE episodes ADD COLUMN score_consistency REAL;
ALTER TABLE episodes ADD COLUMN early_consistency REAL;
ALTER TABLE episodes ADD COLUMN score_fused REAL;
ALTER TABLE episodes ADD COLUMN early_fused REAL;
)sql",
};
static_assert(std::size(kMigrations) == kSchemaVersion);

std::string sqlite_error(sqlite3* db, const std::string& what) {
  return what + ": " + (db ? sqlite3_errmsg(db) : "out of memory");
}

}  // namespace

Statement::~Statement() {
  if (stmt_) sqlite3_finalize(stmt_);
}

Statement::Statement(Statement&& other) noexcept : db_(other.db_), stmt_(other.stmt_) {
  other.stmt_ = nullptr;
}

Statement& Statement::operator=(Statement&& other) noexcept {
  if (this != &other) {
    if (stmt_) sqlite3_finalize(stmt_);
    db_ = other.db_;
    stmt_ = other.stmt_;
    other.stmt_ = nullptr;
  }
  return *this;
}

Statement& Statement::bind(int index, std::int64_t value) {
  sqlite3_bind_int64(stmt_, index, value);
  return *this;
}

Statement& Statement::bind(int index, double value) {
  if (std::isnan(value)) {
    sqlite3_bind_null(stmt_, index);
  } else {
    sqlite3_bind_double(stmt_, index, value);
  }
  return *this;
}

Statement& Statement::bind(int index, std::string_view text) {
  sqlite3_bind_text(stmt_, index, text.data(), int(text.size()), SQLITE_TRANSIENT);
  return *this;
}

Statement& Statement::bind_blob(int index, const void* data, std::size_t bytes) {
  sqlite3_bind_blob(stmt_, index, bytes ? data : "", int(bytes), SQLITE_TRANSIENT);
  return *this;
}

Statement& Statement::bind_null(int index) {
  sqlite3_bind_null(stmt_, index);
  return *this;
}

bool Statement::step() {
  const int rc = sqlite3_step(stmt_);
  if (rc == SQLITE_ROW) return true;
  if (rc == SQLITE_DONE) return false;
  const std::string sql = sqlite3_sql(stmt_) ? sqlite3_sql(stmt_) : "";
  sqlite3_reset(stmt_);
  throw std::runtime_error(sqlite_error(db_, "SQL failed (" + sql.substr(0, 80) + ")"));
}

void Statement::run() {
  while (step()) {
  }
  reset();
}

void Statement::reset() { sqlite3_reset(stmt_); }

bool Statement::is_null(int c) const { return sqlite3_column_type(stmt_, c) == SQLITE_NULL; }
std::int64_t Statement::int64(int c) const { return sqlite3_column_int64(stmt_, c); }
double Statement::real(int c) const {
  return is_null(c) ? std::numeric_limits<double>::quiet_NaN() : sqlite3_column_double(stmt_, c);
}
std::string Statement::text(int c) const {
  const auto* p = sqlite3_column_text(stmt_, c);
  return p ? std::string(reinterpret_cast<const char*>(p), sqlite3_column_bytes(stmt_, c)) : "";
}
std::vector<std::uint8_t> Statement::blob(int c) const {
  const auto* p = static_cast<const std::uint8_t*>(sqlite3_column_blob(stmt_, c));
  return p ? std::vector<std::uint8_t>(p, p + sqlite3_column_bytes(stmt_, c))
           : std::vector<std::uint8_t>{};
}
std::vector<float> Statement::floats(int c) const {
  const auto* p = sqlite3_column_blob(stmt_, c);
  std::vector<float> out(std::size_t(sqlite3_column_bytes(stmt_, c)) / sizeof(float));
  if (p && !out.empty()) std::memcpy(out.data(), p, out.size() * sizeof(float));
  return out;
}
int Statement::columns() const { return sqlite3_column_count(stmt_); }
std::string Statement::column_name(int c) const { return sqlite3_column_name(stmt_, c); }
int Statement::column_type(int c) const { return sqlite3_column_type(stmt_, c); }

Result<std::unique_ptr<Database>> Database::open(const std::string& path, OpenMode mode) {
  if (mode == OpenMode::kReadOnly && !std::filesystem::exists(path)) {
    return Status::Error(path + ": no such database");
  }
  auto opened = open_as(path, mode, false);
  if (opened.ok() || mode != OpenMode::kReadOnly) return opened;
  // A WAL database needs a -shm file to be read. While its writer has it open, the -shm
  // and -wal exist and a reader without write access uses them read-only. Once the
  // writer closed it, both are gone, every commit is in the main file, and a reader
  // that cannot create files in the directory cannot open it at all; read it as
  // immutable instead (the file does not change until a writer creates the -wal).
  std::error_code ec;
  const auto directory = std::filesystem::absolute(path, ec).parent_path();
  const bool writer_gone =
      !std::filesystem::exists(path + "-wal", ec) && !std::filesystem::exists(path + "-shm", ec);
  if (!writer_gone || ::access(directory.c_str(), W_OK) == 0) return opened;
  auto immutable = open_as(path, mode, true);
  return immutable.ok() ? std::move(immutable) : std::move(opened);
}

Result<std::unique_ptr<Database>> Database::open_as(const std::string& path, OpenMode mode,
                                                    bool immutable) {
  sqlite3* db = nullptr;
  int flags = mode == OpenMode::kReadOnly ? SQLITE_OPEN_READONLY
                                          : SQLITE_OPEN_READWRITE | SQLITE_OPEN_CREATE;
  std::string target = path;
  if (immutable) {
    // A URI filename: the path percent-encoded where URI syntax would misread it.
    std::string escaped;
    for (unsigned char c : std::filesystem::absolute(path).string()) {
      if (c == '%' || c == '?' || c == '#' || c <= 0x20 || c >= 0x7f) {
        char hex[4];
        std::snprintf(hex, sizeof hex, "%%%02X", c);
        escaped += hex;
      } else {
        escaped += char(c);
      }
    }
    target = "file:" + escaped + "?immutable=1";
    flags |= SQLITE_OPEN_URI;
  }
  if (sqlite3_open_v2(target.c_str(), &db, flags | SQLITE_OPEN_NOMUTEX, nullptr) != SQLITE_OK) {
    Status s = Status::Error(sqlite_error(db, path + ": cannot open"));
    sqlite3_close(db);
    return s;
  }
  std::unique_ptr<Database> database(new Database(db, path, mode));
  database->immutable_ = immutable;
  sqlite3_busy_timeout(db, 5000);
  try {
    // Reading the schema is the first thing that touches the file: a text file or a
    // random binary fails here with "file is not a database".
    const int version = database->schema_version();
    if (version > kSchemaVersion) {
      return Status::Error(path + ": schema version " + std::to_string(version) +
                           " is newer than this build's " + std::to_string(kSchemaVersion) +
                           " (upgrade Qualm)");
    }
    bool has_tables = false;
    {
      auto st = database->prepare("SELECT count(*) FROM sqlite_master");
      has_tables = st.step() && st.int64(0) > 0;
    }
    if (has_tables) {
      auto st = database->try_prepare("SELECT value FROM meta WHERE key = 'format'");
      if (!st.ok() || !st.value().step() || st.value().text(0) != "qualm-episodes") {
        return Status::Error(path + ": an SQLite database, but not a Qualm episode database");
      }
    }
    if (mode == OpenMode::kReadWrite) {
      database->exec("PRAGMA journal_mode=WAL; PRAGMA synchronous=NORMAL; PRAGMA foreign_keys=ON;");
      if (Status s = database->migrate(); !s.ok()) return s;
    } else if (!has_tables) {
      return Status::Error(path + ": empty database (nothing recorded yet)");
    } else if (version < kSchemaVersion) {
      return Status::Error(path + ": schema version " + std::to_string(version) +
                           " is older than this build's; open it read-write once to migrate");
    }
  } catch (const std::exception& e) {
    return Status::Error(path + ": " + e.what());
  }
  return database;
}

Database::~Database() {
  if (db_) sqlite3_close_v2(db_);
}

void Database::exec(const std::string& sql) {
  char* error = nullptr;
  if (sqlite3_exec(db_, sql.c_str(), nullptr, nullptr, &error) != SQLITE_OK) {
    std::string message = error ? error : "unknown error";
    sqlite3_free(error);
    throw std::runtime_error("SQL failed: " + message);
  }
}

Statement Database::prepare(const std::string& sql) {
  auto r = try_prepare(sql);
  if (!r.ok()) throw std::runtime_error(r.status().message());
  return std::move(r).value();
}

Result<Statement> Database::try_prepare(const std::string& sql) {
  sqlite3_stmt* stmt = nullptr;
  const char* tail = nullptr;
  if (sqlite3_prepare_v2(db_, sql.c_str(), int(sql.size()), &stmt, &tail) != SQLITE_OK) {
    return Status::Error(sqlite_error(db_, "cannot prepare SQL (" + sql.substr(0, 80) + ")"));
  }
  if (!stmt) return Status::Error("empty SQL statement");
  Statement statement(db_, stmt);
  // One statement per call: "SELECT 1; SELECT 2" would otherwise run only the first,
  // silently. What follows may be only white space, semicolons and comments, which
  // SQLite prepares to no statement at all.
  const char* end = sql.c_str() + sql.size();
  while (tail && tail < end) {
    sqlite3_stmt* next = nullptr;
    const char* rest = nullptr;
    const int rc = sqlite3_prepare_v2(db_, tail, int(end - tail), &next, &rest);
    if (next) sqlite3_finalize(next);
    if (rc != SQLITE_OK || next) {
      std::string rest_text(tail, end);
      rest_text.erase(0, rest_text.find_first_not_of(" \t\r\n"));
      return Status::Error("more than one SQL statement (then: " + rest_text.substr(0, 40) +
                           "): run them one at a time");
    }
    if (rest == tail) break;
    tail = rest;
  }
  return statement;
}

int Database::schema_version() {
  auto st = prepare("PRAGMA user_version");
  return st.step() ? int(st.int64(0)) : 0;
}

Status Database::migrate() {
  // Each migration runs in its own write transaction and re-reads the version inside
  // it, so two processes opening a new file at once cannot both apply the same step.
  for (;;) {
    int v = 0;
    try {
      exec("BEGIN IMMEDIATE");
      v = schema_version();
      if (v >= kSchemaVersion) {
        exec("COMMIT");
        return Status::Ok();
      }
      exec(kMigrations[v]);
      exec("PRAGMA user_version = " + std::to_string(v + 1));
      exec("COMMIT");
    } catch (const std::exception& e) {
      sqlite3_exec(db_, "ROLLBACK", nullptr, nullptr, nullptr);
      return Status::Error(path_ + ": migration to schema " + std::to_string(v + 1) +
                           " failed: " + e.what());
    }
  }
}

}  // namespace qualm::storage
