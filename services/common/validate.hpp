// What a Qualm reader accepts: one validator per topic, applied by every reader (the
// uncertainty tracker, the storage service, the dashboard's bridge, replay) before a sample
// changes any state. A sample comes from any participant on the domain, so every field is
// checked: the topic version, non-empty and bounded ids and strings, ranges (steps, task,
// K, H, d, image sizes), sequence lengths against the sizes beside them, finiteness of
// every float and double, IDL enum values. A refused sample is counted by reason, never
// stored or scored.
//
// Checks that need state (steps in order, a known episode) stay with the reader that has
// the state, under the same reason names (`step_not_increasing`, `unknown_episode`).
// Validators are pure functions; DropCounts is not thread-safe (one per dispatcher thread).
#pragma once

#include "services/common/topics.hpp"

#include <array>
#include <cstdint>
#include <optional>
#include <set>
#include <string>
#include <utility>
#include <vector>

namespace qualm::dds {

/// Why a reader refused a sample. The names (drop_reason_name) are stable: they appear in
/// ServiceStatus, logs and the dashboard.
enum class DropReason {
  kVersionMismatch,    // version_mismatch: the peer speaks another TOPIC_VERSION
  kSizeMismatch,       // size_mismatch: a sequence's length disagrees with the sizes beside it
  kNonFinite,          // non_finite: NaN or Inf in a float or double
  kStepNotIncreasing,  // step_not_increasing: a step equal to or before the episode's last
  kUnknownEpisode,     // unknown_episode: no EpisodeEvent start for this robot and episode
  kEmptyId,            // empty_id: robot, episode or service id empty
  kOutOfRange,         // out_of_range: a number or a length outside its bounds (Limits)
  kBadEnum,            // bad_enum: an enum (or enumerated string) value not defined
};
inline constexpr int kDropReasonCount = 8;
const char* drop_reason_name(DropReason reason);

/// The bounds a sample must respect. Generous for any real robot and policy; small enough
/// that no sample can make a reader allocate, loop or cast beyond reason.
struct Limits {
  static constexpr std::size_t kMaxIdBytes = 256;     // robot, episode, service, model ids
  static constexpr std::size_t kMaxTextBytes = 4096;  // instruction, detail, reason
  static constexpr std::uint32_t kMaxSteps = 100000;  // max_steps; every step is < this
  static constexpr std::uint32_t kMaxTask = 10000;
  static constexpr std::uint32_t kMaxSamples = 64;    // K
  static constexpr std::uint32_t kMaxHorizon = 1024;  // H
  static constexpr std::uint32_t kMaxActionDim = 64;  // d
  static constexpr std::size_t kMaxProprio = 64;
  static constexpr std::size_t kMaxImages = 8;
  static constexpr std::uint32_t kMaxImageSide = 4096;
  static constexpr std::size_t kMaxListEntries = 256;  // ServiceStatus drops and robots
};

/// A refusal: the reason, and a sentence naming the field and its value.
struct Invalid {
  DropReason reason;
  std::string detail;
};

/// Each returns nullopt for a sample every reader may use, else why not.
std::optional<Invalid> validate(const topics::Observation& o);
std::optional<Invalid> validate(const topics::PolicyOutput& o);
std::optional<Invalid> validate(const topics::Uncertainty& u);
std::optional<Invalid> validate(const topics::FailureAlert& a);
std::optional<Invalid> validate(const topics::EpisodeEvent& e);
std::optional<Invalid> validate(const topics::ServiceStatus& s);

/// Drop counters by reason, with a warning logged once per (source, reason): a peer that
/// sends bad samples at 20 Hz gets one line, not twenty a second. Remembers at most 1024
/// (source, reason) pairs, so a peer inventing ids cannot grow it.
class DropCounts {
 public:
  /// `service` prefixes the log lines ("uncertainty", "storage").
  explicit DropCounts(std::string service) : service_(std::move(service)) {}

  /// Counts one drop of a sample from `source` (a robot or service id).
  void count(DropReason reason, const std::string& source, const std::string& detail);
  std::uint64_t operator[](DropReason reason) const { return counts_[int(reason)]; }
  std::uint64_t total() const;
  /// The non-zero counters as ServiceStatus entries, in enum order.
  std::vector<topics::DropCount> to_message() const;

 private:
  std::string service_;
  std::array<std::uint64_t, kDropReasonCount> counts_{};
  std::set<std::pair<std::string, int>> logged_;
};

}  // namespace qualm::dds
