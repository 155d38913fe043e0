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
      alerts_(participant.make_reader<topics::FailureAlert>()),
      status_(participant.make_writer<topics::ServiceStatus>()) {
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
  dispatcher_.every(config_.status_period, [this] { publish_status(); });
  dispatcher_.every(std::chrono::milliseconds(100), [this] { expire(); });
}

void StorageService::run() {
  dispatcher_.run();
  if (auto s = writer_->flush(); !s.ok()) spdlog::error("storage: {}", s.message());
  publish_status();
}

bool StorageService::refused(const std::optional<dds::Invalid>& invalid,
                             const std::string& source) {
  ++counters_.received;
  if (!invalid) return false;
  drops_.count(invalid->reason, source, invalid->detail);
  return true;
}

void StorageService::put(storage::Record record) {
  ++counters_.stored;
  writer_->put(std::move(record));
}

bool StorageService::known_or_held(const std::string& robot, const std::string& episode,
                                   storage::Record& record) {
  if (auto it = episodes_.find(episode); it != episodes_.end()) {
    if (it->second.robot_id == robot) return true;
    drops_.count(dds::DropReason::kUnknownEpisode, robot,
                 "episode '" + episode + "' is robot '" + it->second.robot_id + "'s");
    return false;
  }
  auto found = held_.find(robot);
  if (found == held_.end() || found->second.size() < config_.max_held) {
    if (held_total_ >= config_.max_held_total) {
      drops_.count(dds::DropReason::kUnknownEpisode, robot,
                   "episode '" + episode + "' has no start event and " +
                       std::to_string(held_total_) + " samples already wait for theirs");
      return false;
    }
    ++held_total_;
  }
  auto& held = found != held_.end() ? found->second : held_[robot];
  if (held.size() >= config_.max_held) {
    drops_.count(dds::DropReason::kUnknownEpisode, robot,
                 "episode '" + held.front().episode_id + "' has no start event");
    held.pop_front();
  }
  held.push_back({episode, std::move(record), std::chrono::steady_clock::now()});
  return false;
}

void StorageService::expire() {
  const auto now = std::chrono::steady_clock::now();
  std::erase_if(episodes_, [&](const auto& item) {
    return item.second.ended_at && now - *item.second.ended_at > config_.keep_ended;
  });
  for (auto it = held_.begin(); it != held_.end();) {
    auto& held = it->second;
    while (!held.empty() && now - held.front().since > config_.hold_unknown) {
      drops_.count(dds::DropReason::kUnknownEpisode, it->first,
                   "episode '" + held.front().episode_id + "' has no start event");
      held.pop_front();
      --held_total_;
    }
    it = held.empty() ? held_.erase(it) : std::next(it);
  }
}

void StorageService::on_event(const topics::EpisodeEvent& e) {
  if (refused(dds::validate(e), e.robot_id())) return;
  ++counters_.episode_events;
  const auto now = std::chrono::steady_clock::now();
  if (e.phase() == topics::EPISODE_START) {
    // Validated: task <= Limits::kMaxTask and max_steps in 1..Limits::kMaxSteps fit an int.
    put(storage::EpisodeStartRecord{e.episode_id(), e.robot_id(), e.suite(), e.shift(),
                                    int(e.task()), e.seed(), e.instruction(), int(e.max_steps()),
                                    e.model_id(), e.stamp_ns()});
    // A robot runs one episode at a time: an older one that never sent its end is over.
    for (auto& [id, other] : episodes_) {
      if (other.robot_id == e.robot_id() && !other.ended_at && id != e.episode_id()) {
        other.ended_at = now;
      }
    }
    episodes_[e.episode_id()] = Episode{e.robot_id(), std::nullopt};
    // What overtook the start is stored now, in arrival order.
    if (auto it = held_.find(e.robot_id()); it != held_.end()) {
      auto& held = it->second;
      for (auto h = held.begin(); h != held.end();) {
        if (h->episode_id == e.episode_id()) {
          put(std::move(h->record));
          h = held.erase(h);
          --held_total_;
        } else {
          ++h;
        }
      }
    }
  } else {
    put(storage::EpisodeEndRecord{e.episode_id(), e.robot_id(), dds::outcome_name(e.outcome()),
                                  int(e.length()), e.reason(), e.stamp_ns()});
    if (auto it = episodes_.find(e.episode_id());
        it != episodes_.end() && it->second.robot_id == e.robot_id() && !it->second.ended_at) {
      it->second.ended_at = now;  // kept a while: its last samples may still be on the way
    }
    observations_per_episode_.erase(e.episode_id());
  }
}

void StorageService::on_observation(const topics::Observation& o) {
  if (refused(dds::validate(o), o.robot_id())) return;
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
  storage::Record record = std::move(r);
  if (known_or_held(o.robot_id(), o.episode_id(), record)) put(std::move(record));
}

void StorageService::on_output(const topics::PolicyOutput& o) {
  if (refused(dds::validate(o), o.robot_id())) return;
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
  storage::Record record = std::move(c);
  if (known_or_held(o.robot_id(), o.episode_id(), record)) put(std::move(record));
}

void StorageService::on_uncertainty(const topics::Uncertainty& u) {
  if (refused(dds::validate(u), u.robot_id())) return;
  ++counters_.uncertainty;
  storage::Record record = storage::StepRecord{u.episode_id(),
                                               u.robot_id(),
                                               int(u.step()),
                                               int(u.query()),
                                               u.stamp_ns(),
                                               scores_of(u.perturbation()),
                                               scores_of(u.sampling()),
                                               scores_of(u.consistency()),
                                               scores_of(u.fused())};
  if (known_or_held(u.robot_id(), u.episode_id(), record)) put(std::move(record));
}

void StorageService::on_alert(const topics::FailureAlert& a) {
  if (refused(dds::validate(a), a.robot_id())) return;
  ++counters_.alerts;
  storage::Record record =
      storage::AlertRecord{a.episode_id(), a.robot_id(),  a.method(), int(a.step()),
                           a.score(),      a.threshold(), a.alpha(),  a.stamp_ns()};
  if (known_or_held(a.robot_id(), a.episode_id(), record)) put(std::move(record));
}

void StorageService::publish_status() {
  const auto w = writer_->stats();
  topics::ServiceStatus s;
  s.service_id(config_.service_id);
  s.version(topics::TOPIC_VERSION);
  s.stamp_ns(dds::now_ns());
  s.received(counters_.received);
  s.published(counters_.stored);
  s.dropped(drops_.to_message());
  // Records the database refused alone (the rest of their batch was stored).
  if (w.failed) {
    topics::DropCount d;
    d.reason("write_failed");
    d.count(w.failed);
    s.dropped().push_back(d);
  }
  // "ok" unless the database cannot be written: a batch rolled back whole.
  s.state(w.errors ? "error" : "ok");
  s.detail(w.errors ? std::to_string(w.errors) + " batches rolled back; last: " +
                          w.last_error.substr(0, dds::Limits::kMaxTextBytes / 2)
                    : std::string());
  if (!status_.write(s)) ++write_failures_;
  spdlog::info(
      "storage: received={} stored={} dropped={} | events={} observations={} outputs={} "
      "uncertainty={} alerts={} | written={} duplicates={} batches={} failed={} errors={} "
      "encode_errors={} status_write_failures={}",
      counters_.received, counters_.stored, drops_.total(), counters_.episode_events,
      counters_.observations, counters_.policy_outputs, counters_.uncertainty, counters_.alerts,
      w.written, w.duplicates, w.batches, w.failed, w.errors, counters_.encode_errors,
      write_failures_);
  if (w.errors || w.failed) spdlog::error("storage: last write error: {}", w.last_error);
}

}  // namespace qualm::storage_service
