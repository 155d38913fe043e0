// Fuzz target: every DDS topic's reader path, from the bytes a peer on the domain could
// send. The input's first byte picks the topic (kTopics below, the order of idl/qualm.idl),
// the rest is the serialized payload (encapsulation header, then CDR) Fast DDS hands a
// reader. It is deserialized with the generated PubSubType, checked by the topic's
// validator (services/common/validate.hpp) and, only when accepted, given to the code
// that consumes that topic:
//   - the uncertainty tracker (EpisodeEvent, PolicyOutput; an output first gets a start
//     event for its episode, so it is scored), whose Uncertainty and FailureAlert samples
//     must pass their own validators;
//   - the episode writer on a scratch database (every topic but ServiceStatus), with the
//     records storage_service.cpp makes of them, after a start record for the episode;
//   - the dashboard bridge's JSON (dds_bridge.hpp), fleet state and live hub
//     (EpisodeEvent, Uncertainty, FailureAlert, ServiceStatus).
#include "fuzz/fuzz_support.hpp"
#include "services/common/topics.hpp"
#include "services/common/validate.hpp"
#include "services/dashboard/dds_bridge.hpp"
#include "services/dashboard/live.hpp"
#include "services/uncertainty/tracker.hpp"
#include "storage/writer.hpp"

#include <fastcdr/exceptions/Exception.h>
#include <spdlog/spdlog.h>

#include <cstring>
#include <memory>

namespace {

namespace dds = qualm::dds;
namespace topics = qualm::topics;
namespace storage = qualm::storage;

// Deserializes as a DataReader does. False for bytes the reader would discard.
template <typename T>
bool deserialize(const std::uint8_t* data, std::size_t size, T& sample) {
  if (size == 0) return false;
  typename dds::TopicTraits<T>::PubSubType type;
  eprosima::fastrtps::rtps::SerializedPayload_t payload{std::uint32_t(size)};
  std::memcpy(payload.data, data, size);
  payload.length = std::uint32_t(size);
  try {
    return type.deserialize(&payload, &sample);
  } catch (const eprosima::fastcdr::exception::Exception&) {
    // The generated deserialize() catches only NotEnoughMemoryException; a bad
    // encapsulation header throws BadParamException out of it.
    return false;
  }
}

storage::EpisodeWriter& writer() {
  static std::unique_ptr<storage::EpisodeWriter> w = [] {
    auto opened = storage::EpisodeWriter::open((qualm::fuzz::scratch_dir() / "fuzz.db").string());
    if (!opened.ok()) throw std::runtime_error(opened.status().message());
    return std::move(opened).value();
  }();
  return *w;
}

// Stores `record` as the storage service would once the episode has started.
void store(const std::string& robot, const std::string& episode, storage::Record record) {
  writer().put(
      storage::EpisodeStartRecord{episode, robot, "goal", "", 0, 0, "", 100000, "fuzz", 1});
  writer().put(std::move(record));
  (void)writer().flush();  // a record the database refuses is counted, not thrown
}

storage::MethodScores scores_of(const topics::MethodScore& m) {
  return {m.valid(), m.chunk(), m.window(), m.running_max(), m.threshold(), m.alert()};
}

qualm::uncertainty::TrackerConfig tracker_config() {
  qualm::uncertainty::TrackerConfig c;
  c.perturbation_threshold = 0.0;  // alerts fire, so they are checked too
  c.sampling_threshold = 0.0;
  return c;
}

void check_tracker_output(const qualm::uncertainty::TrackerOutput& out) {
  // What the tracker publishes, every reader must accept.
  if (out.uncertainty && dds::validate(*out.uncertainty)) __builtin_trap();
  for (const auto& a : out.alerts)
    if (dds::validate(a)) __builtin_trap();
}

template <typename Json>
void show(const char* type, const Json& j, void (qualm::dashboard::FleetState::*on)(const Json&)) {
  qualm::dashboard::FleetState fleet;
  qualm::dashboard::LiveHub hub;
  (fleet.*on)(j);
  hub.publish(type, j);
  (void)fleet.snapshot();
  (void)fleet.services().dump(-1, ' ', false, nlohmann::json::error_handler_t::replace);
}

void consume(const topics::EpisodeEvent& e) {
  qualm::uncertainty::UncertaintyTracker tracker(tracker_config());
  for (const auto& out : tracker.on_episode_event(e)) check_tracker_output(out);
  if (e.phase() == topics::EPISODE_START) {
    writer().put(storage::EpisodeStartRecord{e.episode_id(), e.robot_id(), e.suite(), e.shift(),
                                             int(e.task()), e.seed(), e.instruction(),
                                             int(e.max_steps()), e.model_id(), e.stamp_ns()});
  } else {
    writer().put(storage::EpisodeEndRecord{e.episode_id(), e.robot_id(),
                                           dds::outcome_name(e.outcome()), int(e.length()),
                                           e.reason(), e.stamp_ns()});
  }
  (void)writer().flush();
  show("episode", qualm::dashboard::to_json(e), &qualm::dashboard::FleetState::on_episode);
}

void consume(const topics::PolicyOutput& o) {
  qualm::uncertainty::UncertaintyTracker tracker(tracker_config());
  topics::EpisodeEvent start;
  start.robot_id(o.robot_id());
  start.version(topics::TOPIC_VERSION);
  start.episode_id(o.episode_id());
  start.phase(topics::EPISODE_START);
  start.suite("goal");
  start.max_steps(dds::Limits::kMaxSteps);
  (void)tracker.on_episode_event(start);
  check_tracker_output(tracker.on_policy_output(o));
  // The same output again: a redelivery is dropped (step_not_increasing), not scored twice.
  const auto again = tracker.on_policy_output(o);
  if (again.uncertainty) __builtin_trap();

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
  c.perturbed = o.perturbed();
  c.sampled = o.sampled();
  c.stamp_ns = o.stamp_ns();
  c.build_isa = o.build_isa();
  c.cpu_model = o.cpu_model();
  c.model_threads = o.model_threads();
  store(o.robot_id(), o.episode_id(), std::move(c));
}

void consume(const topics::Observation& o) {
  storage::ObservationRecord r;
  r.episode_id = o.episode_id();
  r.robot_id = o.robot_id();
  r.step = int(o.step());
  r.stamp_ns = o.stamp_ns();
  r.proprio = o.proprio();
  for (const auto& image : o.images()) {
    // The storage service encodes rgb8 as PNG with OpenCV and stores PNG as it came.
    if (image.encoding() != "png") continue;
    r.frames.push_back({image.camera(), image.width(), image.height(),
                        std::vector<std::uint8_t>(image.data().begin(), image.data().end())});
  }
  store(o.robot_id(), o.episode_id(), std::move(r));
}

void consume(const topics::Uncertainty& u) {
  store(u.robot_id(), u.episode_id(),
        storage::StepRecord{u.episode_id(), u.robot_id(), int(u.step()), int(u.query()),
                            u.stamp_ns(), scores_of(u.perturbation()), scores_of(u.sampling()),
                            scores_of(u.consistency()), scores_of(u.fused())});
  show("uncertainty", qualm::dashboard::to_json(u), &qualm::dashboard::FleetState::on_uncertainty);
}

void consume(const topics::FailureAlert& a) {
  store(a.robot_id(), a.episode_id(),
        storage::AlertRecord{a.episode_id(), a.robot_id(), a.method(), int(a.step()), a.score(),
                             a.threshold(), a.alpha(), a.stamp_ns()});
  show("alert", qualm::dashboard::to_json(a), &qualm::dashboard::FleetState::on_alert);
}

void consume(const topics::ServiceStatus& s) {
  show("status", qualm::dashboard::to_json(s), &qualm::dashboard::FleetState::on_status);
}

template <typename T>
void feed(const std::uint8_t* data, std::size_t size) {
  T sample;
  if (!deserialize(data, size, sample)) return;
  if (dds::validate(sample)) return;  // refused: counted by the reader, changes nothing
  consume(sample);
}

using Feed = void (*)(const std::uint8_t*, std::size_t);
constexpr Feed kTopics[] = {feed<topics::Observation>,  feed<topics::PolicyOutput>,
                            feed<topics::Uncertainty>,  feed<topics::FailureAlert>,
                            feed<topics::EpisodeEvent>, feed<topics::ServiceStatus>};

}  // namespace

extern "C" int LLVMFuzzerInitialize(int*, char***) {
  spdlog::set_level(spdlog::level::off);  // drops are logged once per source: noise here
  return 0;
}

extern "C" int LLVMFuzzerTestOneInput(const std::uint8_t* data, std::size_t size) {
  if (size < 1) return 0;
  kTopics[data[0] % std::size(kTopics)](data + 1, size - 1);
  return 0;
}
