// qualm-storage as a class: subscribes every Qualm topic and writes the episode database
// through one EpisodeWriter (one writer thread, batched, idempotent). Images arrive as
// raw rgb8 (or PNG) and are stored as PNG, every `frame_every`-th observation of an
// episode. Episode events, uncertainty and alerts are transient-local on DDS, so a
// service restarted mid-run receives what it missed (up to the history depth); gaps it
// could not recover show up as `missing_queries` per episode and in ingest counters.
// Thread-safety: run() on one thread; stop() from any thread.
#pragma once

#include "services/common/dispatcher.hpp"
#include "storage/writer.hpp"

#include <chrono>
#include <map>
#include <memory>
#include <string>

namespace qualm::storage_service {

struct StorageConfig {
  std::string db_path = storage::default_database_path();
  int frame_every = 1;       // store frames of every n-th observation (1 = all)
  bool store_chunks = true;  // the K perturbed / sampled chunks (needed for replay)
  storage::WriterOptions writer;
  std::chrono::milliseconds status_period{10000};
};

struct StorageCounters {
  std::uint64_t episode_events = 0, observations = 0, policy_outputs = 0, uncertainty = 0,
                alerts = 0, version_mismatch = 0, encode_errors = 0;
};

class StorageService {
 public:
  /// Opens (creating, migrating) the database; throws std::runtime_error if it cannot.
  StorageService(dds::Participant& participant, StorageConfig config);
  /// Serves until stop(), then flushes every received sample to the database.
  void run();
  void stop() { dispatcher_.stop(); }
  /// Blocks until everything received so far is committed (for tests and shutdown).
  storage::Status flush() { return writer_->flush(); }
  StorageCounters counters() const { return counters_; }

 private:
  void on_event(const topics::EpisodeEvent& e);
  void on_observation(const topics::Observation& o);
  void on_output(const topics::PolicyOutput& o);
  void on_uncertainty(const topics::Uncertainty& u);
  void on_alert(const topics::FailureAlert& a);
  void log_status();

  StorageConfig config_;
  std::unique_ptr<storage::EpisodeWriter> writer_;
  dds::Reader<topics::EpisodeEvent> events_;
  dds::Reader<topics::Observation> observations_;
  dds::Reader<topics::PolicyOutput> outputs_;
  dds::Reader<topics::Uncertainty> uncertainty_;
  dds::Reader<topics::FailureAlert> alerts_;
  dds::Dispatcher dispatcher_;
  std::map<std::string, int> observations_per_episode_;
  StorageCounters counters_;
};

}  // namespace qualm::storage_service
