#include "services/storage/storage_service.hpp"

#include <spdlog/spdlog.h>
#include <opencv2/core.hpp>
#include <opencv2/imgcodecs.hpp>
#include <opencv2/imgproc.hpp>

#include <filesystem>
#include <stdexcept>

namespace qualm::storage_service {
namespace {

storage::MethodScores scores_of(const topics::MethodScore& m) {
  return {m.valid(), m.chunk(), m.window(), m.running_max(), m.threshold(), m.alert()};
}

// rgb8 [h, w, 3] -> PNG bytes. OpenCV wants BGR.
bool encode_png(const topics::Image& image, std::vector<std::uint8_t>& png) {
  if (image.encoding() == "png") {
    png.assign(image.data().begin(), image.data().end());
    return true;
  }
  const int w = image.width(), h = image.height();
  if (image.encoding() != "rgb8" || w <= 0 || h <= 0 ||
      image.data().size() != std::size_t(w) * std::size_t(h) * 3) {
    return false;
  }
  cv::Mat rgb(h, w, CV_8UC3, const_cast<std::uint8_t*>(image.data().data()));
  cv::Mat bgr;
  cv::cvtColor(rgb, bgr, cv::COLOR_RGB2BGR);
  return cv::imencode(".png", bgr, png, {cv::IMWRITE_PNG_COMPRESSION, 3});
}

}  // namespace

StorageService::StorageService(dds::Participant& participant, StorageConfig config)
    : config_(std::move(config)),
      events_(participant.make_reader<topics::EpisodeEvent>()),
      // A recorder must not lose what a slow moment let pile up: deeper history than the
      // services' keep-last 8 (services/qos/qualm.xml, qualm.stream.recorder).
      observations_(participant.make_reader<topics::Observation>(
          dds::TopicTraits<topics::Observation>::name, "qualm.stream.recorder")),
      outputs_(participant.make_reader<topics::PolicyOutput>(
          dds::TopicTraits<topics::PolicyOutput>::name, "qualm.stream.recorder")),
      // The steps of an episode: after a restart the writers' histories arrive all at
      // once (512 observations per robot among them), and a keep-last 256 reader lost the
      // newest steps' predecessors while storage worked through them.
      uncertainty_(participant.make_reader<topics::Uncertainty>(
          dds::TopicTraits<topics::Uncertainty>::name, "qualm.state.recorder")),
      alerts_(participant.make_reader<topics::FailureAlert>()) {
  if (config_.frame_every < 1) throw std::runtime_error("frame_every must be >= 1");
  if (const auto dir = std::filesystem::path(config_.db_path).parent_path(); !dir.empty()) {
    std::filesystem::create_directories(dir);
  }
  auto writer = storage::EpisodeWriter::open(config_.db_path, config_.writer);
  if (!writer.ok()) throw std::runtime_error(writer.status().message());
  writer_ = std::move(writer).value();
  dispatcher_.on<topics::EpisodeEvent>(events_, [this](auto& e) { on_event(e); });
  dispatcher_.on<topics::Observation>(observations_, [this](auto& o) { on_observation(o); });
  dispatcher_.on<topics::PolicyOutput>(outputs_, [this](auto& o) { on_output(o); });
  dispatcher_.on<topics::Uncertainty>(uncertainty_, [this](auto& u) { on_uncertainty(u); });
  dispatcher_.on<topics::FailureAlert>(alerts_, [this](auto& a) { on_alert(a); });
  dispatcher_.every(config_.status_period, [this] { log_status(); });
}

void StorageService::run() {
  dispatcher_.run();
  if (auto s = writer_->flush(); !s.ok()) spdlog::error("storage: {}", s.message());
  log_status();
}

void StorageService::on_event(const topics::EpisodeEvent& e) {
  if (!dds::has_current_version(e)) {
    ++counters_.version_mismatch;
    return;
  }
  ++counters_.episode_events;
  if (e.phase() == topics::EPISODE_START) {
    writer_->put(storage::EpisodeStartRecord{e.episode_id(), e.robot_id(), e.suite(), e.shift(),
                                             int(e.task()), e.seed(), e.instruction(),
                                             int(e.max_steps()), e.model_id(), e.stamp_ns()});
  } else {
    writer_->put(storage::EpisodeEndRecord{e.episode_id(), e.robot_id(),
                                           dds::outcome_name(e.outcome()), int(e.length()),
                                           e.reason(), e.stamp_ns()});
    observations_per_episode_.erase(e.episode_id());
  }
}

void StorageService::on_observation(const topics::Observation& o) {
  if (!dds::has_current_version(o)) {
    ++counters_.version_mismatch;
    return;
  }
  ++counters_.observations;
  storage::ObservationRecord r;
  r.episode_id = o.episode_id();
  r.robot_id = o.robot_id();
  r.step = int(o.step());
  r.stamp_ns = o.stamp_ns();
  r.proprio = o.proprio();
  const int index = observations_per_episode_[o.episode_id()]++;
  if (index % config_.frame_every == 0) {
    for (const auto& image : o.images()) {
      storage::FrameRecord f{image.camera(), image.width(), image.height(), {}};
      if (!encode_png(image, f.png)) {
        ++counters_.encode_errors;
        continue;
      }
      r.frames.push_back(std::move(f));
    }
  }
  writer_->put(std::move(r));
}

void StorageService::on_output(const topics::PolicyOutput& o) {
  if (!dds::has_current_version(o)) {
    ++counters_.version_mismatch;
    return;
  }
  ++counters_.policy_outputs;
  storage::ChunkRecord c;
  c.episode_id = o.episode_id();
  c.robot_id = o.robot_id();
  c.step = int(o.step());
  c.model_id = o.model_id();
  c.head = o.head();
  c.horizon = o.horizon();
  c.action_dim = o.action_dim();
  c.samples = o.samples();
  c.sigma = o.sigma();
  c.inference_ms = o.inference_ms();
  c.nominal = o.nominal();
  if (config_.store_chunks) {
    c.perturbed = o.perturbed();
    c.sampled = o.sampled();
  }
  c.stamp_ns = o.stamp_ns();
  c.build_isa = o.build_isa();
  c.cpu_model = o.cpu_model();
  c.model_threads = o.model_threads();
  writer_->put(std::move(c));
}

void StorageService::on_uncertainty(const topics::Uncertainty& u) {
  if (!dds::has_current_version(u)) {
    ++counters_.version_mismatch;
    return;
  }
  ++counters_.uncertainty;
  writer_->put(storage::StepRecord{u.episode_id(), u.robot_id(), int(u.step()), int(u.query()),
                                   u.stamp_ns(), scores_of(u.perturbation()),
                                   scores_of(u.sampling())});
}

void StorageService::on_alert(const topics::FailureAlert& a) {
  if (!dds::has_current_version(a)) {
    ++counters_.version_mismatch;
    return;
  }
  ++counters_.alerts;
  writer_->put(storage::AlertRecord{a.episode_id(), a.robot_id(), a.method(), int(a.step()),
                                    a.score(), a.threshold(), a.alpha(), a.stamp_ns()});
}

void StorageService::log_status() {
  const auto w = writer_->stats();
  spdlog::info(
      "storage: events={} observations={} outputs={} uncertainty={} alerts={} | written={} "
      "duplicates={} batches={} errors={} version_mismatch={} encode_errors={}",
      counters_.episode_events, counters_.observations, counters_.policy_outputs,
      counters_.uncertainty, counters_.alerts, w.written, w.duplicates, w.batches, w.errors,
      counters_.version_mismatch, counters_.encode_errors);
  if (w.errors) spdlog::error("storage: last write error: {}", w.last_error);
}

}  // namespace qualm::storage_service
