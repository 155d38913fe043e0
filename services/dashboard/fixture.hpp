// Synthetic episode databases for the dashboard's tests, benchmark and demos, written
// through the storage library (EpisodeWriter): robots running episodes of the four
// suites and their shifts, per-query scores of the four detectors (perturbation and
// consistency rise after a failure's onset, sampling barely; fused is the Bonferroni
// -ln p of the other three's running scores against a synthetic calibration), nominal
// chunks, stored frames of both cameras (rendered by the simulator, sim::Episode driven
// by the scripted expert, encoded with cv::imencode), alerts, two eval runs (the older
// one without the consistency and fused keys) and one replay report in the JSON shapes
// docs/api.md defines. Not a simulation: a fixture.
#pragma once

#include "storage/status.hpp"

#include <cstdint>
#include <string>
#include <vector>

namespace qualm::dashboard {

struct FixtureOptions {
  int robots = 3;
  int episodes = 24;     // in all, dealt to the robots in turn
  int running = 0;       // per robot, its last episodes are left running (no end)
  int min_queries = 30;  // policy queries per episode (4 control steps each)
  int max_queries = 75;
  int frame_every = 4;   // store frames every this many queries; 0: no frames
  int frame_size = 96;   // square frames, pixels
  bool eval_run = true;  // add an eval run and a replay report
  std::uint64_t seed = 1;
  std::uint64_t t0_ns = 0;                // first episode's start; 0: so the last starts about now
  double threshold_perturbation = 0.012;  // the calibrated delta the fixture alerts at
  double threshold_sampling = 0.02;
  double threshold_consistency = 0.015;
  double alpha_fused = 0.1;  // the fused detector alerts at -ln(alpha_fused) (about 2.303)
};

/// Writes a new database at `path` (which must not exist yet).
storage::Status write_fixture(const std::string& path, const FixtureOptions& options);

}  // namespace qualm::dashboard
