#include "services/common/validate.hpp"

#include <spdlog/spdlog.h>

#include <cmath>
#include <numeric>

namespace qualm::dds {
namespace {

using L = Limits;

std::optional<Invalid> fail(DropReason reason, std::string detail) {
  return Invalid{reason, std::move(detail)};
}

// The first failing check wins; each returns nullopt when its field is fine.
#define QUALM_CHECK(expr)              \
  do {                                 \
    if (auto bad = (expr)) return bad; \
  } while (0)

std::optional<Invalid> check_version(std::uint32_t version) {
  if (version == topics::TOPIC_VERSION) return std::nullopt;
  return fail(DropReason::kVersionMismatch, "topic version " + std::to_string(version) +
                                                ", expected " +
                                                std::to_string(topics::TOPIC_VERSION));
}

std::optional<Invalid> check_id(const char* field, const std::string& id) {
  if (id.empty()) return fail(DropReason::kEmptyId, std::string(field) + " is empty");
  if (id.size() > L::kMaxIdBytes) {
    return fail(DropReason::kOutOfRange, std::string(field) + " has " + std::to_string(id.size()) +
                                             " bytes (at most " + std::to_string(L::kMaxIdBytes) +
                                             ")");
  }
  return std::nullopt;
}

// A string that may be empty but not unbounded.
std::optional<Invalid> check_text(const char* field, const std::string& s,
                                  std::size_t max = L::kMaxTextBytes) {
  if (s.size() <= max) return std::nullopt;
  return fail(DropReason::kOutOfRange, std::string(field) + " has " + std::to_string(s.size()) +
                                           " bytes (at most " + std::to_string(max) + ")");
}

std::optional<Invalid> check_range(const char* field, std::uint64_t value, std::uint64_t lo,
                                   std::uint64_t hi) {
  if (value >= lo && value <= hi) return std::nullopt;
  return fail(DropReason::kOutOfRange, std::string(field) + " " + std::to_string(value) +
                                           " is outside " + std::to_string(lo) + ".." +
                                           std::to_string(hi));
}

std::optional<Invalid> check_step(const char* field, std::uint32_t step) {
  return check_range(field, step, 0, L::kMaxSteps - 1);
}

std::optional<Invalid> check_finite(const char* field, double v) {
  if (std::isfinite(v)) return std::nullopt;
  return fail(DropReason::kNonFinite, std::string(field) + " is " + std::to_string(v));
}

std::optional<Invalid> check_finite(const char* field, const std::vector<float>& v) {
  for (std::size_t i = 0; i < v.size(); ++i) {
    if (!std::isfinite(v[i])) {
      return fail(DropReason::kNonFinite,
                  std::string(field) + "[" + std::to_string(i) + "] is " + std::to_string(v[i]));
    }
  }
  return std::nullopt;
}

std::optional<Invalid> check_size(const char* field, std::size_t size, std::size_t expected,
                                  const std::string& why) {
  if (size == expected) return std::nullopt;
  return fail(DropReason::kSizeMismatch, std::string(field) + " has " + std::to_string(size) +
                                             " values, " + why + " = " + std::to_string(expected));
}

std::optional<Invalid> check_score(const char* method, const topics::MethodScore& m) {
  const std::string f(method);
  QUALM_CHECK(check_finite((f + ".chunk").c_str(), m.chunk()));
  QUALM_CHECK(check_finite((f + ".window").c_str(), m.window()));
  QUALM_CHECK(check_finite((f + ".running_max").c_str(), m.running_max()));
  // +inf is the uncalibrated threshold; NaN and -inf mean nothing.
  if (std::isnan(m.threshold()) || m.threshold() == -INFINITY) {
    return fail(DropReason::kNonFinite, f + ".threshold is " + std::to_string(m.threshold()));
  }
  return std::nullopt;
}

std::optional<Invalid> check_image(std::size_t index, const topics::Image& image) {
  const std::string f = "images[" + std::to_string(index) + "]";
  QUALM_CHECK(check_text((f + ".camera").c_str(), image.camera(), L::kMaxIdBytes));
  QUALM_CHECK(check_range((f + ".width").c_str(), image.width(), 1, L::kMaxImageSide));
  QUALM_CHECK(check_range((f + ".height").c_str(), image.height(), 1, L::kMaxImageSide));
  const std::size_t raw = std::size_t(image.width()) * image.height() * 3;
  if (image.encoding() == "rgb8") {
    return check_size((f + ".data").c_str(), image.data().size(), raw,
                      "width*height*3 = " + std::to_string(image.width()) + "*" +
                          std::to_string(image.height()) + "*3");
  }
  if (image.encoding() == "png") {
    // A PNG is compressed but never empty, and never much larger than its pixels.
    return check_range((f + ".data bytes").c_str(), image.data().size(), 1, 2 * raw + 4096);
  }
  return fail(DropReason::kBadEnum,
              f + ".encoding '" + image.encoding().substr(0, 32) + "' is not rgb8 or png");
}

}  // namespace

const char* drop_reason_name(DropReason reason) {
  switch (reason) {
    case DropReason::kVersionMismatch:
      return "version_mismatch";
    case DropReason::kSizeMismatch:
      return "size_mismatch";
    case DropReason::kNonFinite:
      return "non_finite";
    case DropReason::kStepNotIncreasing:
      return "step_not_increasing";
    case DropReason::kUnknownEpisode:
      return "unknown_episode";
    case DropReason::kEmptyId:
      return "empty_id";
    case DropReason::kOutOfRange:
      return "out_of_range";
    case DropReason::kBadEnum:
      return "bad_enum";
  }
  return "unknown";
}

std::optional<Invalid> validate(const topics::Observation& o) {
  QUALM_CHECK(check_version(o.version()));
  QUALM_CHECK(check_id("robot_id", o.robot_id()));
  QUALM_CHECK(check_id("episode_id", o.episode_id()));
  QUALM_CHECK(check_step("step", o.step()));
  QUALM_CHECK(check_text("suite", o.suite(), L::kMaxIdBytes));
  QUALM_CHECK(check_text("shift", o.shift(), L::kMaxIdBytes));
  QUALM_CHECK(check_range("task", o.task(), 0, L::kMaxTask));
  QUALM_CHECK(check_text("instruction", o.instruction()));
  QUALM_CHECK(check_range("proprio length", o.proprio().size(), 0, L::kMaxProprio));
  QUALM_CHECK(check_finite("proprio", o.proprio()));
  QUALM_CHECK(check_range("images length", o.images().size(), 0, L::kMaxImages));
  for (std::size_t i = 0; i < o.images().size(); ++i) QUALM_CHECK(check_image(i, o.images()[i]));
  return std::nullopt;
}

std::optional<Invalid> validate(const topics::PolicyOutput& o) {
  QUALM_CHECK(check_version(o.version()));
  QUALM_CHECK(check_id("robot_id", o.robot_id()));
  QUALM_CHECK(check_id("episode_id", o.episode_id()));
  QUALM_CHECK(check_step("step", o.step()));
  QUALM_CHECK(check_text("model_id", o.model_id(), L::kMaxIdBytes));
  QUALM_CHECK(check_text("head", o.head(), L::kMaxIdBytes));
  QUALM_CHECK(check_text("build_isa", o.build_isa(), L::kMaxIdBytes));
  QUALM_CHECK(check_text("cpu_model", o.cpu_model(), L::kMaxIdBytes));
  QUALM_CHECK(check_range("samples (K)", o.samples(), 1, L::kMaxSamples));
  QUALM_CHECK(check_range("horizon (H)", o.horizon(), 1, L::kMaxHorizon));
  QUALM_CHECK(check_range("action_dim (d)", o.action_dim(), 1, L::kMaxActionDim));
  const std::size_t chunk = std::size_t(o.horizon()) * o.action_dim();
  const std::string hd =
      "H*d = " + std::to_string(o.horizon()) + "*" + std::to_string(o.action_dim());
  const std::string khd = "K*H*d = " + std::to_string(o.samples()) + "*" +
                          std::to_string(o.horizon()) + "*" + std::to_string(o.action_dim());
  QUALM_CHECK(check_size("nominal", o.nominal().size(), chunk, hd));
  QUALM_CHECK(check_size("perturbed", o.perturbed().size(), o.samples() * chunk, khd));
  if (!o.sampled().empty()) {
    QUALM_CHECK(check_size("sampled", o.sampled().size(), o.samples() * chunk, khd));
  }
  QUALM_CHECK(check_finite("sigma", o.sigma()));
  if (o.sigma() < 0) return fail(DropReason::kOutOfRange, "sigma " + std::to_string(o.sigma()));
  QUALM_CHECK(check_finite("inference_ms", o.inference_ms()));
  QUALM_CHECK(check_finite("nominal", o.nominal()));
  QUALM_CHECK(check_finite("perturbed", o.perturbed()));
  QUALM_CHECK(check_finite("sampled", o.sampled()));
  return std::nullopt;
}

std::optional<Invalid> validate(const topics::Uncertainty& u) {
  QUALM_CHECK(check_version(u.version()));
  QUALM_CHECK(check_id("robot_id", u.robot_id()));
  QUALM_CHECK(check_id("episode_id", u.episode_id()));
  QUALM_CHECK(check_step("step", u.step()));
  QUALM_CHECK(check_step("query", u.query()));
  QUALM_CHECK(check_score("perturbation", u.perturbation()));
  QUALM_CHECK(check_score("sampling", u.sampling()));
  QUALM_CHECK(check_score("consistency", u.consistency()));
  QUALM_CHECK(check_score("fused", u.fused()));
  return std::nullopt;
}

std::optional<Invalid> validate(const topics::FailureAlert& a) {
  QUALM_CHECK(check_version(a.version()));
  QUALM_CHECK(check_id("robot_id", a.robot_id()));
  QUALM_CHECK(check_id("episode_id", a.episode_id()));
  QUALM_CHECK(check_step("step", a.step()));
  // The detector names of uq::kMethods (this library does not depend on uq/).
  const std::string& m = a.method();
  if (m != "perturbation" && m != "sampling" && m != "consistency" && m != "fused") {
    return fail(DropReason::kBadEnum, "method '" + a.method().substr(0, 32) +
                                          "' is not perturbation, sampling, consistency or fused");
  }
  QUALM_CHECK(check_finite("score", a.score()));
  QUALM_CHECK(check_finite("threshold", a.threshold()));  // an alert needs a threshold
  QUALM_CHECK(check_finite("alpha", a.alpha()));
  QUALM_CHECK(check_range("max_steps", a.max_steps(), 1, L::kMaxSteps));
  return std::nullopt;
}

std::optional<Invalid> validate(const topics::EpisodeEvent& e) {
  QUALM_CHECK(check_version(e.version()));
  QUALM_CHECK(check_id("robot_id", e.robot_id()));
  QUALM_CHECK(check_id("episode_id", e.episode_id()));
  if (e.phase() != topics::EPISODE_START && e.phase() != topics::EPISODE_END) {
    return fail(DropReason::kBadEnum, "phase " + std::to_string(std::uint32_t(e.phase())));
  }
  // The IDL enums are uint32_t on the wire: any value can arrive.
  if (std::uint32_t(e.outcome()) > std::uint32_t(topics::OUTCOME_ABORTED)) {
    return fail(DropReason::kBadEnum, "outcome " + std::to_string(std::uint32_t(e.outcome())));
  }
  QUALM_CHECK(check_text("suite", e.suite(), L::kMaxIdBytes));
  QUALM_CHECK(check_text("shift", e.shift(), L::kMaxIdBytes));
  QUALM_CHECK(check_text("model_id", e.model_id(), L::kMaxIdBytes));
  QUALM_CHECK(check_text("instruction", e.instruction()));
  QUALM_CHECK(check_text("reason", e.reason()));
  QUALM_CHECK(check_range("task", e.task(), 0, L::kMaxTask));
  // At the end, step and length are the episode's length, which may equal max_steps.
  QUALM_CHECK(check_range("step", e.step(), 0, L::kMaxSteps));
  QUALM_CHECK(check_range("length", e.length(), 0, L::kMaxSteps));
  if (e.phase() == topics::EPISODE_START) {
    QUALM_CHECK(check_range("max_steps", e.max_steps(), 1, L::kMaxSteps));
  } else {
    QUALM_CHECK(check_range("max_steps", e.max_steps(), 0, L::kMaxSteps));
  }
  return std::nullopt;
}

std::optional<Invalid> validate(const topics::ServiceStatus& s) {
  QUALM_CHECK(check_version(s.version()));
  QUALM_CHECK(check_id("service_id", s.service_id()));
  if (!s.state().empty() && s.state() != "ok" && s.state() != "degraded" && s.state() != "error") {
    return fail(DropReason::kBadEnum,
                "state '" + s.state().substr(0, 32) + "' is not ok, degraded or error");
  }
  QUALM_CHECK(check_text("detail", s.detail()));
  QUALM_CHECK(check_range("dropped length", s.dropped().size(), 0, L::kMaxListEntries));
  for (const auto& d : s.dropped()) QUALM_CHECK(check_id("dropped reason", d.reason()));
  QUALM_CHECK(check_range("robots length", s.robots().size(), 0, L::kMaxListEntries));
  for (const auto& robot : s.robots()) QUALM_CHECK(check_id("robots entry", robot));
  return std::nullopt;
}

#undef QUALM_CHECK

void DropCounts::count(DropReason reason, const std::string& source, const std::string& detail) {
  ++counts_[int(reason)];
  if (logged_.size() >= 1024) return;
  const std::string who = source.substr(0, Limits::kMaxIdBytes);
  if (logged_.insert({who, int(reason)}).second) {
    spdlog::warn("{}: dropping a sample from '{}': {}: {} (logged once per source and reason)",
                 service_, who, drop_reason_name(reason), detail);
  }
}

std::uint64_t DropCounts::total() const {
  return std::accumulate(counts_.begin(), counts_.end(), std::uint64_t{0});
}

std::vector<topics::DropCount> DropCounts::to_message() const {
  std::vector<topics::DropCount> out;
  for (int r = 0; r < kDropReasonCount; ++r) {
    if (counts_[r] == 0) continue;
    topics::DropCount d;
    d.reason(drop_reason_name(DropReason(r)));
    d.count(counts_[r]);
    out.push_back(std::move(d));
  }
  return out;
}

}  // namespace qualm::dds
