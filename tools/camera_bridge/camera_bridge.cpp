// qualm-camera-bridge: an example robot bridge. It shows what a real robot's side of a
// Qualm deployment publishes and reads, with a camera (or a video file) instead of a
// robot: one episode of Observations built from the frames, the EpisodeEvent start and
// end around them (so the uncertainty service scores the episode), and on the terminal
// every PolicyOutput (step, first action, inference time), Uncertainty and FailureAlert
// that come back.
//
// What it does not do, and a real bridge must: read the arm's state into `proprio` (here
// the --proprio values, unchanged) and execute the nominal chunk's actions (here they are
// printed). The step counter advances by --open-loop per answer, as if the first
// open-loop actions had been executed, so steps mean what they mean for qualm-robot.
#include "base/cli.hpp"
#include "install/version.hpp"
#include "services/common/dispatcher.hpp"
#include "services/common/service_flags.hpp"

#include <spdlog/spdlog.h>
#include <CLI/CLI.hpp>
#include <opencv2/imgproc.hpp>
#include <opencv2/videoio.hpp>

#include <atomic>
#include <chrono>
#include <cstdio>
#include <optional>
#include <sstream>
#include <thread>

namespace qualm::bridge {
namespace {

using namespace std::chrono_literals;
using Clock = std::chrono::steady_clock;

struct BridgeConfig {
  std::string robot_id = "robot-1";
  std::optional<int> camera;  // a camera index (/dev/videoN) ...
  std::string video;          // ... or a video file
  std::optional<int> wrist_camera;
  std::string wrist_video;  // empty and no wrist camera: the main frame serves as both views
  std::string instruction = "put the red cube in the bowl";
  std::string suite = "camera";  // recorded with the episode (e.g. the storage's suite column)
  std::uint32_t task = 0;
  std::optional<std::uint64_t> seed;  // the policy's per-episode noise; default: start time
  std::uint32_t max_steps = 300;      // control steps (20 Hz); the early cut's base
  int open_loop = 4;                  // control steps per policy answer
  int frames_per_query = 1;           // video frames consumed per query
  int image_size = 64;                // what the deployed policy expects (rgb8, square)
  std::vector<float> proprio = std::vector<float>(8, 0.f);
  double rate_hz = 0;  // queries per second; 0: as fast as the policy answers
  std::chrono::milliseconds answer_timeout{5000};
  std::chrono::milliseconds discovery_timeout{20000};
  std::chrono::milliseconds reply_timeout{3000};  // for the last scores after the end event
  std::string outcome = "aborted";                // the bridge has no verdict of its own
};

topics::Outcome parse_outcome(const std::string& s) {
  if (s == "success") return topics::OUTCOME_SUCCESS;
  if (s == "failure") return topics::OUTCOME_FAILURE;
  return topics::OUTCOME_ABORTED;
}

// Opens a camera index or a video file; throws naming which and why.
cv::VideoCapture open_source(const std::optional<int>& camera, const std::string& video,
                             const char* role) {
  cv::VideoCapture capture;
  if (camera) {
    if (!capture.open(*camera)) {
      throw std::runtime_error(std::string("cannot open the ") + role + " camera " +
                               std::to_string(*camera) + " (is /dev/video" +
                               std::to_string(*camera) + " there and free?)");
    }
  } else if (!capture.open(video)) {
    throw std::runtime_error(std::string("cannot open the ") + role + " video " + video +
                             " (OpenCV has no reader for it, or it is not a video)");
  }
  return capture;
}

// A frame as the policy wants it: the centre square, resized to `size`, RGB row-major.
topics::Image to_image(const cv::Mat& bgr, int size, const std::string& camera) {
  const int side = std::min(bgr.cols, bgr.rows);
  const cv::Mat square = bgr(cv::Rect((bgr.cols - side) / 2, (bgr.rows - side) / 2, side, side));
  cv::Mat resized, rgb;
  cv::resize(square, resized, cv::Size(size, size), 0, 0, cv::INTER_AREA);
  cv::cvtColor(resized, rgb, bgr.channels() == 1 ? cv::COLOR_GRAY2RGB : cv::COLOR_BGR2RGB);
  topics::Image image;
  image.camera(camera);
  image.width(std::uint16_t(size));
  image.height(std::uint16_t(size));
  image.encoding("rgb8");
  // cvtColor allocates `rgb` afresh, so its rows are contiguous.
  image.data(std::vector<std::uint8_t>(rgb.ptr(), rgb.ptr() + std::size_t(size) * size * 3));
  return image;
}

class CameraBridge {
 public:
  CameraBridge(dds::Participant& participant, BridgeConfig config)
      : config_(std::move(config)),
        domain_(participant.domain_id()),
        events_(participant.make_writer<topics::EpisodeEvent>()),
        observations_(participant.make_writer<topics::Observation>()),
        outputs_(participant.make_reader<topics::PolicyOutput>()),
        scores_(participant.make_reader<topics::Uncertainty>()),
        alerts_(participant.make_reader<topics::FailureAlert>()),
        main_(open_source(config_.camera, config_.video, "main")) {
    if (config_.wrist_camera || !config_.wrist_video.empty())
      wrist_ = open_source(config_.wrist_camera, config_.wrist_video, "wrist");
  }

  /// Runs one episode until the video ends, max_steps, or stop(). Returns the exit status.
  int run();
  void stop() { stopping_ = true; }

 private:
  bool wait_for_policy();
  bool next_frame(cv::VideoCapture& capture, cv::Mat& frame);
  void publish_event(topics::EpisodePhase phase, std::uint32_t length, topics::Outcome outcome,
                     const std::string& reason);
  std::optional<topics::PolicyOutput> wait_for_answer(std::uint32_t step);
  void print_replies();

  BridgeConfig config_;
  int domain_;
  std::string episode_id_;
  std::uint64_t seed_ = 0;
  dds::Writer<topics::EpisodeEvent> events_;
  dds::Writer<topics::Observation> observations_;
  dds::Reader<topics::PolicyOutput> outputs_;
  dds::Reader<topics::Uncertainty> scores_;
  dds::Reader<topics::FailureAlert> alerts_;
  cv::VideoCapture main_;
  std::optional<cv::VideoCapture> wrist_;
  std::atomic<bool> stopping_{false};
  std::uint32_t last_scored_step_ = 0;
  bool scored_any_ = false;
  int answers_ = 0, scores_seen_ = 0, alerts_seen_ = 0;
};

bool CameraBridge::wait_for_policy() {
  const auto deadline = Clock::now() + config_.discovery_timeout;
  while (!stopping_ && Clock::now() < deadline) {
    if (observations_.matched_readers() > 0 && outputs_.matched_writers() > 0) return true;
    std::this_thread::sleep_for(20ms);
  }
  return false;
}

bool CameraBridge::next_frame(cv::VideoCapture& capture, cv::Mat& frame) {
  // Skip frames so a video plays at its own pace against the control steps.
  for (int i = 1; i < config_.frames_per_query; ++i) capture.grab();
  return capture.read(frame) && !frame.empty();
}

void CameraBridge::publish_event(topics::EpisodePhase phase, std::uint32_t length,
                                 topics::Outcome outcome, const std::string& reason) {
  topics::EpisodeEvent e;
  e.robot_id(config_.robot_id);
  e.version(topics::TOPIC_VERSION);
  e.episode_id(episode_id_);
  e.step(phase == topics::EPISODE_START ? 0 : length);
  e.stamp_ns(dds::now_ns());
  e.phase(phase);
  e.suite(config_.suite);
  e.task(config_.task);
  e.seed(seed_);
  e.instruction(config_.instruction);
  e.max_steps(config_.max_steps);
  e.outcome(outcome);
  e.length(length);
  e.reason(reason);
  if (!events_.write(e)) spdlog::warn("camera-bridge: DDS refused an episode event");
}

std::optional<topics::PolicyOutput> CameraBridge::wait_for_answer(std::uint32_t step) {
  const auto deadline = Clock::now() + config_.answer_timeout;
  while (!stopping_ && Clock::now() < deadline) {
    if (!outputs_.raw()->wait_for_unread_message(eprosima::fastrtps::Duration_t(0, 100000000)))
      continue;
    for (auto& out : outputs_.take()) {
      // Other robots' answers and an older episode's late ones are not ours.
      if (out.robot_id() == config_.robot_id && out.episode_id() == episode_id_ &&
          out.step() == step)
        return std::move(out);
    }
  }
  return std::nullopt;
}

void CameraBridge::print_replies() {
  for (const auto& u : scores_.take()) {
    if (u.robot_id() != config_.robot_id || u.episode_id() != episode_id_) continue;
    ++scores_seen_;
    scored_any_ = true;
    last_scored_step_ = std::max(last_scored_step_, u.step());
    const auto& p = u.perturbation();
    std::printf("step %4u  uncertainty  U_pert %.5f (max %.5f, delta %g)%s", u.step(), p.window(),
                p.running_max(), p.threshold(), p.alert() ? " [alerted]" : "");
    if (u.sampling().valid()) std::printf("  U_samp %.5f", u.sampling().window());
    std::printf("\n");
  }
  for (const auto& a : alerts_.take()) {
    if (a.robot_id() != config_.robot_id || a.episode_id() != episode_id_) continue;
    ++alerts_seen_;
    std::printf(">>> FAILURE ALERT step %u: %s U=%.5f > delta=%.5f (alpha %g)\n", a.step(),
                a.method().c_str(), a.score(), a.threshold(), a.alpha());
  }
  std::fflush(stdout);
}

int CameraBridge::run() {
  if (!wait_for_policy()) {
    if (stopping_) return 1;
    throw std::runtime_error("no policy service matched on domain " + std::to_string(domain_) +
                             " within " + std::to_string(config_.discovery_timeout.count()) +
                             " ms (is qualm-policy running there?)");
  }
  std::this_thread::sleep_for(200ms);  // let the other readers (uncertainty, storage) match too
  const std::uint64_t start_ms = dds::now_ns() / 1000000;
  seed_ = config_.seed.value_or(start_ms);
  episode_id_ = config_.robot_id + "-" + std::to_string(start_ms);
  std::fprintf(stderr, "camera-bridge: episode %s (seed %llu) on domain %d: \"%s\"\n",
               episode_id_.c_str(), static_cast<unsigned long long>(seed_), domain_,
               config_.instruction.c_str());
  publish_event(topics::EPISODE_START, 0, topics::OUTCOME_NONE, "");

  std::uint32_t step = 0;
  std::string reason;
  topics::Outcome outcome = parse_outcome(config_.outcome);
  const auto period = config_.rate_hz > 0
                          ? std::chrono::duration_cast<Clock::duration>(
                                std::chrono::duration<double>(1.0 / config_.rate_hz))
                          : Clock::duration::zero();
  auto next_query = Clock::now();
  cv::Mat frame, wrist_frame;
  while (!stopping_ && step < config_.max_steps) {
    if (!next_frame(main_, frame)) {
      reason = "the video ended";
      break;
    }
    if (wrist_ && !next_frame(*wrist_, wrist_frame)) {
      reason = "the wrist video ended";
      break;
    }
    topics::Observation o;
    o.robot_id(config_.robot_id);
    o.version(topics::TOPIC_VERSION);
    o.episode_id(episode_id_);
    o.step(step);
    o.stamp_ns(dds::now_ns());
    o.suite(config_.suite);
    o.task(config_.task);
    o.instruction(config_.instruction);
    o.proprio(config_.proprio);
    o.images({to_image(frame, config_.image_size, "agentview"),
              to_image(wrist_ ? wrist_frame : frame, config_.image_size, "wrist")});
    if (!observations_.write(o)) spdlog::warn("camera-bridge: DDS refused an observation");

    const auto answer = wait_for_answer(step);
    if (!answer) {
      if (stopping_) break;
      outcome = topics::OUTCOME_ABORTED;
      reason = "no policy answer within " + std::to_string(config_.answer_timeout.count()) +
               " ms at step " + std::to_string(step);
      std::fprintf(stderr,
                   "camera-bridge: %s (the policy service drops observations it cannot use, "
                   "e.g. images that are not rgb8 %dx%d; its log says why)\n",
                   reason.c_str(), config_.image_size, config_.image_size);
      break;
    }
    ++answers_;
    const int d = answer->action_dim();
    std::printf("step %4u  policy %s (%s, K=%u)  action[0] [", step, answer->model_id().c_str(),
                answer->head().c_str(), unsigned(answer->samples()));
    for (int i = 0; i < d && std::size_t(i) < answer->nominal().size(); ++i)
      std::printf("%s%+.3f", i ? " " : "", answer->nominal()[std::size_t(i)]);
    std::printf("]  inference %.1f ms\n", answer->inference_ms());
    print_replies();

    step += std::uint32_t(config_.open_loop);
    if (period > Clock::duration::zero()) {
      next_query += period;
      std::this_thread::sleep_until(next_query);
    }
  }
  if (stopping_) reason = "stopped";
  if (reason.empty()) reason = "max steps reached";
  // The bridge saw no verdict: the episode ends aborted unless --outcome says otherwise.
  publish_event(topics::EPISODE_END, step, outcome,
                outcome == topics::OUTCOME_ABORTED ? "camera bridge: " + reason : "");
  // The last query's score may still be on its way.
  const auto wait_end = Clock::now() + config_.reply_timeout;
  const std::uint32_t last_query_step =
      step >= std::uint32_t(config_.open_loop) ? step - std::uint32_t(config_.open_loop) : 0;
  while (answers_ > 0 && !stopping_ && Clock::now() < wait_end &&
         !(scored_any_ && last_scored_step_ >= last_query_step)) {
    std::this_thread::sleep_for(20ms);
    print_replies();
  }
  std::fprintf(stderr,
               "camera-bridge: %s ended after %u steps (%s): %d policy outputs, %d uncertainty "
               "scores, %d failure alerts\n",
               episode_id_.c_str(), step, reason.c_str(), answers_, scores_seen_, alerts_seen_);
  return answers_ > 0 ? 0 : 1;
}

}  // namespace
}  // namespace qualm::bridge

int main(int argc, char** argv) {
  // First, before any thread exists, so every thread inherits the blocked signals.
  qualm::dds::StopOnSignals signals;

  CLI::App app{
      "qualm-camera-bridge: an example robot bridge. Publishes one episode of Observations from\n"
      "a camera or a video file (with its EpisodeEvent start and end) and prints the policy\n"
      "service's PolicyOutputs and the uncertainty service's scores and FailureAlerts."};
  app.set_version_flag("--version", qualm::install::version_line("qualm-camera-bridge"));
  app.get_formatter()->column_width(30);
  qualm::bridge::BridgeConfig c;
  qualm::dds::ServiceFlags flags;
  std::vector<float> proprio;
  int answer_timeout_ms = 5000, discovery_timeout_ms = 20000;
  auto* camera = app.add_option("--camera", c.camera, "camera index (/dev/videoN)")
                     ->check(CLI::NonNegativeNumber);
  auto* video = app.add_option("--video", c.video, "video file instead of a camera")
                    ->check(CLI::ExistingFile);
  camera->excludes(video);
  auto* wrist_camera = app.add_option("--wrist-camera", c.wrist_camera,
                                      "second camera for the wrist view (default: the main "
                                      "frame serves as both views)")
                           ->check(CLI::NonNegativeNumber);
  app.add_option("--wrist-video", c.wrist_video, "video file for the wrist view")
      ->check(CLI::ExistingFile)
      ->excludes(wrist_camera);
  app.add_option("--robot-id", c.robot_id, "this robot's id (the DDS key)")->capture_default_str();
  app.add_option("--instruction", c.instruction, "the task, in words")->capture_default_str();
  app.add_option("--suite", c.suite, "suite recorded with the episode")->capture_default_str();
  app.add_option("--task", c.task, "task index recorded with the episode")->capture_default_str();
  app.add_option("--seed", c.seed,
                 "episode seed (the policy's perturbation noise; default: the start time in ms)");
  app.add_option("--max-steps", c.max_steps, "episode length limit in control steps (20 Hz)")
      ->capture_default_str()
      ->check(CLI::Range(1, 100000));
  app.add_option("--open-loop", c.open_loop, "control steps per policy answer")
      ->capture_default_str()
      ->check(CLI::Range(1, 64));
  app.add_option("--frames-per-query", c.frames_per_query, "video frames consumed per query")
      ->capture_default_str()
      ->check(CLI::Range(1, 1000));
  app.add_option("--image-size", c.image_size,
                 "side of the square rgb8 images sent (the policy's model decides; flow-kp3: 64)")
      ->capture_default_str()
      ->check(CLI::Range(8, 1024));
  app.add_option("--proprio", proprio,
                 "8 comma-separated values sent as the arm's state (EEF position 3, axis-angle "
                 "3, fingers 2; default zeros: this example has no arm)")
      ->delimiter(',');
  app.add_option("--rate", c.rate_hz, "queries per second (0: as fast as the policy answers)")
      ->capture_default_str()
      ->check(CLI::Range(0.0, 1000.0));
  app.add_option("--timeout-ms", answer_timeout_ms, "end the episode when no answer comes in time")
      ->capture_default_str()
      ->check(CLI::PositiveNumber);
  app.add_option("--discovery-timeout-ms", discovery_timeout_ms,
                 "give up when no policy service is found in time")
      ->capture_default_str()
      ->check(CLI::PositiveNumber);
  app.add_option("--outcome", c.outcome, "the episode's outcome to report at its end")
      ->capture_default_str()
      ->check(CLI::IsMember({"success", "failure", "aborted"}));
  flags.add_to(app);
  app.footer(qualm::base::exit_codes_help());
  if (auto code = qualm::base::parse(app, argc, argv, "qualm-camera-bridge")) return *code;
  qualm::base::set_log_pattern("qualm-camera-bridge", true);
  if (!c.camera && c.video.empty()) {
    std::fprintf(stderr, "qualm-camera-bridge: give --camera N or --video FILE\n");
    return qualm::base::kExitUsage;
  }
  if (!proprio.empty() && proprio.size() != 8) {
    std::fprintf(stderr,
                 "qualm-camera-bridge: --proprio needs 8 comma-separated numbers, got %zu\n",
                 proprio.size());
    return qualm::base::kExitUsage;
  }

  try {
    if (!proprio.empty()) c.proprio = proprio;
    c.answer_timeout = std::chrono::milliseconds(answer_timeout_ms);
    c.discovery_timeout = std::chrono::milliseconds(discovery_timeout_ms);
    // First: it sets the log level everything after it logs at.
    const qualm::dds::ParticipantOptions options =
        flags.apply("qualm-camera-bridge/" + c.robot_id, "robot", {c.robot_id});
    qualm::dds::Participant participant(options);
    qualm::bridge::CameraBridge bridge(participant, c);
    auto stopping = signals.stop_with([&] { bridge.stop(); });
    return bridge.run();
  } catch (const std::exception& e) {
    std::fprintf(stderr, "qualm-camera-bridge: %s\n", e.what());
    return 1;
  }
}
