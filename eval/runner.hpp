// Runs many rollouts on worker threads (episodes in parallel, each worker's model
// queries single-threaded so the cores are not oversubscribed), appending each finished
// episode to a JSON-lines file so a killed run resumes where it stopped.
#pragma once

#include "eval/rollout.hpp"

#include <functional>
#include <string>
#include <vector>

namespace qualm::eval {

/// Makes the calling thread's model queries single-threaded (OpenMP), as every
/// run_episodes worker does: episodes run in parallel instead, and results do not depend
/// on how many cores a query would otherwise be split over.
void use_one_thread_per_query();

/// Outcomes already in a run's episodes.jsonl (empty if the file does not exist). A
/// truncated last line (a run killed mid-write) is ignored.
std::vector<EpisodeOutcome> read_outcomes(const std::string& jsonl_path);

struct RunProgress {
  int done = 0, total = 0;
  double elapsed_s = 0, eta_s = 0;
  const EpisodeOutcome* last = nullptr;
};

/// Runs every spec not yet in `jsonl_path`, `threads` at a time, appending each result
/// as it finishes; returns all outcomes (old and new) in spec order. `progress` is called
/// (under a lock) after each episode.
std::vector<EpisodeOutcome> run_episodes(
    const model::Weights& weights, const sim::SceneLibrary& library,
    const std::vector<EpisodeSpec>& specs, const RolloutConfig& config, int threads,
    const std::string& jsonl_path, const std::function<void(const RunProgress&)>& progress = {});

}  // namespace qualm::eval
