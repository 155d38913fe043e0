// The episode database: one SQLite file, its schema and migrations, and a thin RAII
// layer over sqlite3 (connection, prepared statement). The schema is documented in
// docs/storage.md; `kSchemaVersion` is stored in PRAGMA user_version and migrations
// run in order on open (read-write only).
//
// Thread-safety: a Database is one connection; use it from one thread at a time.
// The episode writer (writer.hpp) owns its own connection on its own thread; readers
// (query tools, the dashboard) open their own read-only connections.
#pragma once

#include "storage/status.hpp"

#include <cstdint>
#include <memory>
#include <span>
#include <string>
#include <string_view>
#include <vector>

struct sqlite3;
struct sqlite3_stmt;

namespace qualm::storage {

inline constexpr int kSchemaVersion = 4;

/// The episode database every Qualm program uses unless told otherwise: $QUALM_DB, else
/// data/qualm.db (relative to the working directory). One definition, so `qualm demo`,
/// qualm-storage, `qualm query`, `qualm replay`, `qualm eval --db` and qualm-dashboard
/// meet in the same file.
std::string default_database_path();

enum class OpenMode { kReadWrite, kReadOnly };

/// A prepared statement. Bind parameters are 1-based, as in SQLite.
class Statement {
 public:
  Statement() = default;
  Statement(sqlite3* db, sqlite3_stmt* stmt) : db_(db), stmt_(stmt) {}
  ~Statement();
  Statement(Statement&& other) noexcept;
  Statement& operator=(Statement&& other) noexcept;
  Statement(const Statement&) = delete;
  Statement& operator=(const Statement&) = delete;

  Statement& bind(int index, std::int64_t value);
  Statement& bind(int index, int value) { return bind(index, std::int64_t(value)); }
  Statement& bind(int index, std::uint64_t value) { return bind(index, std::int64_t(value)); }
  Statement& bind(int index, std::uint32_t value) { return bind(index, std::int64_t(value)); }
  Statement& bind(int index, double value);
  Statement& bind(int index, std::string_view text);
  Statement& bind(int index, const char* text) { return bind(index, std::string_view(text)); }
  Statement& bind(int index, const std::string& text) {
    return bind(index, std::string_view(text));
  }
  Statement& bind_blob(int index, const void* data, std::size_t bytes);
  Statement& bind_null(int index);

  /// Steps once: true while a row is available, false when done; errors throw
  /// std::runtime_error with SQLite's message (the writer turns them into a Status).
  bool step();
  /// Runs to completion, then resets for reuse (bindings are kept until rebound).
  void run();
  void reset();

  bool is_null(int column) const;
  std::int64_t int64(int column) const;
  double real(int column) const;  // NULL reads as NaN
  std::string text(int column) const;
  std::vector<std::uint8_t> blob(int column) const;
  std::vector<float> floats(int column) const;  // a BLOB of little-endian float32
  int columns() const;
  std::string column_name(int column) const;
  /// SQLite's type of a column in the current row: 1 int, 2 float, 3 text, 4 blob, 5 null.
  int column_type(int column) const;

 private:
  sqlite3* db_ = nullptr;
  sqlite3_stmt* stmt_ = nullptr;
};

class Database {
 public:
  /// Opens (read-write: creating and migrating) the database at `path`. A file that is
  /// not SQLite, not a Qualm episode database, or newer than this build is an error
  /// that says so. Read-only needs no write access: while a writer has the database
  /// open, SQLite reads its `-shm` and `-wal` read-only; after the writer closed it
  /// (no `-wal` left) in a directory this process cannot write, where SQLite could not
  /// create the `-shm` it wants, the file is opened as immutable (immutable() says so).
  static Result<std::unique_ptr<Database>> open(const std::string& path,
                                                OpenMode mode = OpenMode::kReadWrite);
  ~Database();
  Database(const Database&) = delete;
  Database& operator=(const Database&) = delete;

  /// Runs one or more SQL statements without results; throws std::runtime_error.
  void exec(const std::string& sql);
  /// Prepares one statement; throws std::runtime_error naming the SQL on error.
  Statement prepare(const std::string& sql);
  /// The same, returning a Status instead (for SQL typed by a user).
  Result<Statement> try_prepare(const std::string& sql);

  int schema_version();
  const std::string& path() const { return path_; }
  bool read_only() const { return mode_ == OpenMode::kReadOnly; }
  /// Opened immutable (see open()): it does not see a writer that opens the file later;
  /// drop it once `path() + "-wal"` exists.
  bool immutable() const { return immutable_; }
  sqlite3* raw() const { return db_; }

 private:
  Database(sqlite3* db, std::string path, OpenMode mode)
      : db_(db), path_(std::move(path)), mode_(mode) {}
  static Result<std::unique_ptr<Database>> open_as(const std::string& path, OpenMode mode,
                                                   bool immutable);
  Status migrate();

  sqlite3* db_ = nullptr;
  std::string path_;
  OpenMode mode_;
  bool immutable_ = false;
};

/// float32 values as a BLOB (little-endian, as on every machine Qualm runs on).
inline std::span<const std::uint8_t> as_bytes(const std::vector<float>& v) {
  return {reinterpret_cast<const std::uint8_t*>(v.data()), v.size() * sizeof(float)};
}

}  // namespace qualm::storage
