// What a replay reads from an episode database: the selected episodes and, for each, the
// recorded query steps (proprio, both camera frames decoded to rgb8, the recorded scores
// and nominal chunk) and the settings the recording ran with (model, head, K, sigma,
// thresholds). Read-only: everything goes through storage::EpisodeReader.
//
// Thread-safety: the functions are reentrant; an EpisodeReader is one per thread.
#pragma once

#include "storage/query.hpp"

#include <array>
#include <cstdint>
#include <limits>
#include <string>
#include <vector>

namespace qualm::replay {

/// Which episodes to replay: explicit ids (each must exist, any outcome) or, when there
/// are none, every episode matching `filter` (running episodes only if asked).
struct Selection {
  storage::EpisodeFilter filter;
  std::vector<std::string> episode_ids;
  bool include_running = false;
};

/// The episodes of `selection`, oldest first. An error Status names an unknown id, a bad
/// filter, or says that nothing matched (with the filter).
storage::Result<std::vector<storage::EpisodeRow>> select_episodes(storage::EpisodeReader& reader,
                                                                  const Selection& selection);

/// The filter as JSON, for the report's "source.filter" (only the fields that are set).
nlohmann::json filter_json(const Selection& selection);

/// One recorded policy query.
struct RecordedQuery {
  int step = 0;                                // control step (20 Hz)
  std::array<float, 8> proprio{};              // as the robot sent it
  int image_size = 0;                          // S (square frames)
  std::vector<std::uint8_t> agentview, wrist;  // U8 [S, S, 3] rgb8, empty if not stored
  bool has_scores = false;                     // a steps row exists for this query
  storage::StepRow scores;                     // recorded u, U, alerts, nominal chunk [H, d]
};

constexpr double kNoThreshold = std::numeric_limits<double>::quiet_NaN();

/// One recorded episode, ready to replay.
struct RecordedEpisode {
  storage::EpisodeRow row;
  std::string model_id;  // of the recorded chunks (else the episode row's)
  std::string head;      // of the recorded chunks ("" when none were stored)
  int K = 0;
  double sigma = 0;
  bool sampling = false;  // the recording has sampled chunks (the flow head's baseline)
  // The recording policy's build (model/build_info.hpp); "" / 0 when not recorded.
  std::string build_isa, cpu_model;
  int model_threads = 0;
  std::vector<RecordedQuery> queries;  // in step order, one per stored observation
  // Per method (uq::kMethods order: perturbation, sampling, consistency, fused): the
  // recorded first crossing (an alert flag of a step, or a stored FailureAlert) and
  // threshold.
  std::array<bool, 4> alerted{};
  std::array<int, 4> first_alert_step{-1, -1, -1, -1};
  std::array<double, 4> threshold{kNoThreshold, kNoThreshold, kNoThreshold,
                                  kNoThreshold};  // NaN: uncalibrated (or not scored)

  /// Steps without both camera frames (recorded with `qualm-storage --frame-every N > 1`).
  std::vector<int> steps_without_frames() const;
};

/// Loads an episode's observations, frames (decoded from PNG), recorded scores and
/// settings. `with_frames = false` skips decoding the images (for reports only).
storage::Result<RecordedEpisode> load_episode(storage::EpisodeReader& reader,
                                              const storage::EpisodeRow& row,
                                              bool with_frames = true);

/// PNG (as stored, any 8-bit colour layout OpenCV reads) to rgb8 [h, w, 3]. Returns false
/// when the bytes are not a PNG image.
bool decode_png_rgb8(const std::vector<std::uint8_t>& png, std::vector<std::uint8_t>& rgb,
                     int& width, int& height);
/// rgb8 [h, w, 3] to PNG, as the storage service encodes frames (tests build databases
/// with it).
std::vector<std::uint8_t> encode_png_rgb8(const std::vector<std::uint8_t>& rgb, int width,
                                          int height);

}  // namespace qualm::replay
