// qualm-storage as a class: subscribes every Qualm topic and writes the episode database
// through one EpisodeWriter (one writer thread, batched, idempotent). Images arrive as
// raw rgb8 (or PNG) and are stored as PNG, every `frame_every`-th observation of an
// episode. Episode events, uncertainty and alerts are transient-local on DDS, so a
// service restarted mid-run receives what it missed (up to the history depth); gaps it
// could not recover show up as `missing_queries` per episode and in ingest counters.
//
// Nothing is stored that a reader would refuse: every sample passes its topic's validator
// (services/common/validate.hpp), and a stream sample, step or alert is kept only for an
// episode whose start it has seen. One that overtook its start is held (up to
// `hold_unknown`, `max_held` per robot) and stored when the start comes, else dropped as
// unknown_episode. Drops are counted by reason and published with the received and stored
// counts in a ServiceStatus ("storage") every status period.
// Thread-safety: run() on one thread; stop() from any thread.
#pragma once

#include "services/common/dispatcher.hpp"
#include "services/common/validate.hpp"
#include "storage/writer.hpp"

#include <chrono>
#include <deque>
#include <map>
#include <memory>
#include <optional>
#include <string>

namespace qualm::storage_service {

struct StorageConfig {
  std::string db_path = storage::default_database_path();
  int frame_every = 1;       // store frames of every n-th observation (1 = all)
  bool store_chunks = true;  // the K perturbed / sampled chunks (needed for replay)
  storage::WriterOptions writer;
  std::chrono::milliseconds status_period{10000};  // ServiceStatus + one log line
  std::string service_id = "storage";
  // How long a sample waits for its start: longer than the uncertainty service's 2 s, since
  // a restarted recorder gets every start again at once with everything else.
  std::chrono::milliseconds hold_unknown{5000};
  // Per robot: a restarted recorder gets each robot's stream histories (512 chunks, 512
  // observations) and up to 4096 steps at once, possibly before the starts they belong to.
  std::size_t max_held = 8192;
  // Over all robots: ids are the sender's to choose, so a peer inventing robots must not
  // grow the held samples without bound. Beyond it a new sample is dropped, not held.
  std::size_t max_held_total = 65536;
  std::chrono::milliseconds keep_ended{60000};  // late samples of an ended episode still count
};

/// Accepted samples per topic (after validation), and what was refused.
struct StorageCounters {
  std::uint64_t episode_events = 0, observations = 0, policy_outputs = 0, uncertainty = 0,
                alerts = 0, encode_errors = 0;
  std::uint64_t received = 0;  // every sample taken, valid or not
  std::uint64_t stored = 0;    // records handed to the writer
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
  std::uint64_t dropped(dds::DropReason reason) const { return drops_[reason]; }

 private:
  void on_event(const topics::EpisodeEvent& e);
  void on_observation(const topics::Observation& o);
  void on_output(const topics::PolicyOutput& o);
  void on_uncertainty(const topics::Uncertainty& u);
  void on_alert(const topics::FailureAlert& a);
  void publish_status();
  // Counts the sample as received; true (and counted by reason) if `invalid` refuses it.
  bool refused(const std::optional<dds::Invalid>& invalid, const std::string& source);
  // Whether a sample of `episode` may be stored now; holds it (returns false) while its
  // start may still come, drops it when the episode is unknown or another robot's.
  bool known_or_held(const std::string& robot, const std::string& episode, storage::Record& r);
  void put(storage::Record record);
  void expire();

  StorageConfig config_;
  std::unique_ptr<storage::EpisodeWriter> writer_;
  dds::Reader<topics::EpisodeEvent> events_;
  dds::Reader<topics::Observation> observations_;
  dds::Reader<topics::PolicyOutput> outputs_;
  dds::Reader<topics::Uncertainty> uncertainty_;
  dds::Reader<topics::FailureAlert> alerts_;
  dds::Writer<topics::ServiceStatus> status_;
  dds::Dispatcher dispatcher_;
  std::map<std::string, int> observations_per_episode_;
  struct Episode {
    std::string robot_id;
    std::optional<std::chrono::steady_clock::time_point> ended_at;
  };
  std::map<std::string, Episode> episodes_;  // by episode id: started, recently ended
  struct Held {
    std::string episode_id;
    storage::Record record;
    std::chrono::steady_clock::time_point since;
  };
  std::map<std::string, std::deque<Held>> held_;  // by robot
  std::size_t held_total_ = 0;                    // over every robot's deque
  StorageCounters counters_;
  dds::DropCounts drops_{"storage"};
  std::uint64_t write_failures_ = 0;
};

}  // namespace qualm::storage_service
