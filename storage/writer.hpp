// EpisodeWriter: the one writer of an episode database. Callers put() records from any
// thread; one writer thread commits them in batched transactions with prepared
// statements. Writes are idempotent: every row has a unique key and a redelivered record
// changes nothing (counted as a duplicate). Episode summaries (scores, queries, gaps,
// alerts) are recomputed from the stored steps for every episode a batch touches. A record
// the database cannot hold (empty ids, max_steps <= 0, a negative step) or whose SQL fails
// is undone alone and counted (`failed`); the rest of its batch commits.
//
// Thread-safety: put(), flush() and stats() are thread-safe. Owns its connection.
#pragma once

#include "storage/database.hpp"
#include "storage/records.hpp"
#include "storage/status.hpp"

#include <chrono>
#include <condition_variable>
#include <deque>
#include <memory>
#include <mutex>
#include <thread>

namespace qualm::storage {

struct WriterOptions {
  int max_batch = 4096;                      // records per transaction at most
  std::chrono::milliseconds max_delay{100};  // a record waits at most this long
  double early_fraction = 0.7;               // early score cut (uq::early_step_limit)
};

struct WriterStats {
  std::uint64_t enqueued = 0;
  std::uint64_t written = 0;     // records that changed the database
  std::uint64_t duplicates = 0;  // records already stored (redeliveries)
  std::uint64_t rows = 0;        // rows inserted or updated, summaries excluded
  std::uint64_t batches = 0;
  std::uint64_t failed = 0;  // records refused or failed alone (their batch committed the rest)
  std::uint64_t errors = 0;  // batches rolled back whole (e.g. the disk is full)
  std::string last_error;
};

class EpisodeWriter {
 public:
  /// Opens (creating and migrating) the database and starts the writer thread.
  static Result<std::unique_ptr<EpisodeWriter>> open(const std::string& path,
                                                     WriterOptions options = {});
  /// Flushes what was put, then stops the thread.
  ~EpisodeWriter();
  EpisodeWriter(const EpisodeWriter&) = delete;
  EpisodeWriter& operator=(const EpisodeWriter&) = delete;

  void put(Record record);
  /// Blocks until every record put before the call is committed. Returns the first
  /// error since the previous flush: a record that failed alone (a savepoint per record:
  /// the rest of its batch is committed), or a batch rolled back whole; both are counted.
  Status flush();
  WriterStats stats() const;
  const std::string& path() const { return path_; }

 private:
  EpisodeWriter(std::unique_ptr<Database> db, WriterOptions options);
  void loop();
  void write_batch(std::deque<Record>& batch);

  struct Statements;
  std::unique_ptr<Database> db_;
  std::unique_ptr<Statements> statements_;
  WriterOptions options_;
  std::string path_;

  mutable std::mutex mutex_;
  std::condition_variable wake_, done_;
  std::deque<Record> queue_;
  std::uint64_t put_count_ = 0, committed_count_ = 0, flush_target_ = 0;
  bool stopping_ = false;
  Status pending_error_;
  WriterStats stats_;
  std::thread thread_;
};

}  // namespace qualm::storage
