#include "uq/uncertainty.hpp"

#include <Eigen/Core>

#include <algorithm>
#include <cmath>
#include <stdexcept>
#include <string>

namespace qualm::uq {

double chunk_disagreement(std::span<const float> chunks, const ChunkShape& shape) {
  if (shape.samples < 1 || shape.horizon < 1 || shape.action_dim < 1) {
    throw std::invalid_argument("chunk_disagreement: K, H and d must be positive");
  }
  if (chunks.size() != shape.size()) {
    throw std::invalid_argument("chunk_disagreement: got " + std::to_string(chunks.size()) +
                                " values, expected K*H*d = " + std::to_string(shape.size()));
  }
  const Eigen::Index k = shape.samples;
  const Eigen::Index n = Eigen::Index(shape.horizon) * shape.action_dim;
  // Rows are samples, columns the H*d action entries; accumulate in double so the
  // variance of nearly equal chunks does not cancel catastrophically.
  const Eigen::MatrixXd a =
      Eigen::Map<const Eigen::Matrix<float, Eigen::Dynamic, Eigen::Dynamic, Eigen::RowMajor>>(
          chunks.data(), k, n)
          .cast<double>();
  const Eigen::RowVectorXd mean = a.colwise().mean();
  const double sum_of_variances = (a.rowwise() - mean).array().square().sum() / double(k);
  return sum_of_variances / double(n);
}

double overlap_disagreement(std::span<const float> previous, std::span<const float> current,
                            int shift, int horizon, int action_dim) {
  if (horizon < 1 || action_dim < 1) {
    throw std::invalid_argument("overlap_disagreement: H and d must be positive");
  }
  const std::size_t size = std::size_t(horizon) * action_dim;
  if (previous.size() != size || current.size() != size) {
    throw std::invalid_argument("overlap_disagreement: got " + std::to_string(previous.size()) +
                                " and " + std::to_string(current.size()) +
                                " values, expected H*d = " + std::to_string(size) + " each");
  }
  if (shift < 1 || shift >= horizon) {
    throw std::invalid_argument("overlap_disagreement: shift " + std::to_string(shift) +
                                " must be in 1..H-1 = 1.." + std::to_string(horizon - 1) +
                                " (shift >= H leaves no overlap)");
  }
  // previous[shift + h] and current[h] are the same future step h of the current query.
  const std::size_t offset = std::size_t(shift) * action_dim;
  const std::size_t n = size - offset;
  double sum = 0.0;
  for (std::size_t i = 0; i < n; ++i) {
    const double diff = double(previous[offset + i]) - double(current[i]);
    sum += diff * diff / 4.0;  // population variance of the pair {a, b}
  }
  return sum / double(n);
}

WindowedScore::WindowedScore(int window) : window_(window) {
  if (window < 1) throw std::invalid_argument("windowed_score: window must be >= 1");
}

double WindowedScore::push(double u) {
  last_.push_back(u);
  if (int(last_.size()) > window_) last_.pop_front();
  // Sum the window afresh instead of keeping a running sum: windows are tiny, and a
  // fresh sum cannot drift, so a service and an offline re-score agree bit for bit.
  double sum = 0.0;
  for (double v : last_) sum += v;
  return sum / double(last_.size());
}

void WindowedScore::reset() { last_.clear(); }

std::vector<double> windowed_scores(std::span<const double> u, int window) {
  WindowedScore w(window);
  std::vector<double> out;
  out.reserve(u.size());
  for (double v : u) out.push_back(w.push(v));
  return out;
}

int early_step_limit(int max_steps, double fraction) {
  if (max_steps < 0) throw std::invalid_argument("early_step_limit: max_steps must be >= 0");
  if (!(fraction >= 0.0 && fraction <= 1.0)) {
    throw std::invalid_argument("early_step_limit: fraction must be in [0, 1]");
  }
  // The small epsilon keeps 0.7 * 220 = 154 exact despite 0.7's binary representation.
  return int(std::floor(fraction * double(max_steps) + 1e-9));
}

double episode_score(std::span<const double> windowed) {
  double best = -std::numeric_limits<double>::infinity();
  for (double v : windowed) best = std::max(best, v);
  return best;
}

double early_episode_score(std::span<const double> windowed, std::span<const int> steps,
                           int max_steps, double fraction) {
  if (windowed.size() != steps.size()) {
    throw std::invalid_argument("early_episode_score: windowed and steps differ in length");
  }
  const int limit = early_step_limit(max_steps, fraction);
  double best = -std::numeric_limits<double>::infinity();
  for (std::size_t i = 0; i < windowed.size(); ++i) {
    if (steps[i] < limit) best = std::max(best, windowed[i]);
  }
  return best;
}

EpisodeMonitor::EpisodeMonitor(MonitorConfig config)
    : config_(config),
      window_(config.window),
      early_limit_(early_step_limit(config.max_steps, config.early_fraction)) {}

MonitorUpdate EpisodeMonitor::push(int step, double u) {
  MonitorUpdate next = last_;
  next.chunk = u;
  next.window = window_.push(u);
  next.running_max = std::max(next.running_max, next.window);
  if (step < early_limit_) next.running_max_early = std::max(next.running_max_early, next.window);
  next.first_alert = false;
  if (!next.alert && config_.threshold && next.window > *config_.threshold) {
    next.alert = true;
    next.first_alert = true;
    first_alert_step_ = step;
  }
  ++queries_;
  last_ = next;
  return next;
}

MonitorUpdate EpisodeMonitor::push(int step, std::span<const float> chunks,
                                   const ChunkShape& shape) {
  return push(step, chunk_disagreement(chunks, shape));
}

}  // namespace qualm::uq
