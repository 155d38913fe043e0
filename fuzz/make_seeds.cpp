// Writes the binary seeds of fuzz/corpus/: one serialized, valid sample per topic
// (fuzz_topics: the topic's index byte, then the payload as Fast DDS sends it) and a tiny
// weights file (fuzz_weights). Usage: fuzz_make_seeds <fuzz/corpus directory>.
#include "model/weights.hpp"
#include "services/common/topics.hpp"
#include "services/common/validate.hpp"
#include "tests/tiny_model.hpp"
#include "tests/topic_samples.hpp"

#include <cmath>
#include <cstdio>
#include <filesystem>
#include <fstream>
#include <random>

namespace {

namespace fs = std::filesystem;
namespace topics = qualm::topics;

void write(const fs::path& path, const std::string& bytes) {
  fs::create_directories(path.parent_path());
  std::ofstream(path, std::ios::binary).write(bytes.data(), std::streamsize(bytes.size()));
  std::printf("%s: %zu bytes\n", path.c_str(), bytes.size());
}

// `index` is the topic's position in fuzz_topics.cpp's kTopics.
template <typename T>
void topic_seed(const fs::path& dir, const std::string& name, char index, T sample) {
  if (auto invalid = qualm::dds::validate(sample)) {
    std::fprintf(stderr, "%s: the seed is refused: %s\n", name.c_str(), invalid->detail.c_str());
    std::exit(1);
  }
  typename qualm::dds::TopicTraits<T>::PubSubType type;
  eprosima::fastrtps::rtps::SerializedPayload_t payload(type.getSerializedSizeProvider(&sample)());
  if (!type.serialize(&sample, &payload)) std::exit(1);
  write(dir / "fuzz_topics" / name,
        std::string(1, index) + std::string(reinterpret_cast<char*>(payload.data), payload.length));
}

topics::MethodScore score(double u, double threshold, bool valid = true) {
  topics::MethodScore m;
  m.valid(valid);
  m.chunk(u);
  m.window(u);
  m.running_max(u);
  m.threshold(threshold);
  m.alert(u > threshold);
  return m;
}

}  // namespace

int main(int argc, char** argv) {
  if (argc != 2) {
    std::fprintf(stderr, "usage: %s <fuzz/corpus directory>\n", argv[0]);
    return 2;
  }
  const fs::path dir = argv[1];
  std::mt19937_64 rng(7);

  topics::Observation o;
  o.robot_id("robot-1");
  o.version(topics::TOPIC_VERSION);
  o.episode_id("ep-1");
  o.step(4);
  o.suite("goal");
  o.instruction("pick up the black can");
  o.proprio(std::vector<float>(8, 0.5f));
  topics::Image rgb;
  rgb.camera("agentview");
  rgb.width(2);
  rgb.height(2);
  rgb.encoding("rgb8");
  rgb.data(std::vector<std::uint8_t>(12, 128));
  topics::Image png = rgb;
  png.camera("wrist");
  png.encoding("png");
  png.data({0x89, 'P', 'N', 'G', '\r', '\n', 0x1a, '\n'});
  o.images({rgb, png});
  topic_seed(dir, "observation", 0, o);

  topic_seed(dir, "policy_output_flow", 1,
             qualm::test::policy_output("robot-1", "ep-1", 4, 3, {0.f, 0.1f, 0.05f}, rng));
  topic_seed(dir, "policy_output_l1", 1,
             qualm::test::policy_output("robot-1", "ep-1", 8, 2, {0.f, 0.1f, -1.f}, rng, "l1"));

  topics::Uncertainty u;
  u.robot_id("robot-1");
  u.version(topics::TOPIC_VERSION);
  u.episode_id("ep-1");
  u.step(4);
  u.query(1);
  u.perturbation(score(0.02, 0.012));
  u.sampling(score(0, 0, false));
  u.consistency(score(0.004, INFINITY));
  u.fused(score(1.2, 2.302585));  // -ln(0.1): the Bonferroni threshold at alpha 0.1
  topic_seed(dir, "uncertainty", 2, u);

  topics::FailureAlert a;
  a.robot_id("robot-1");
  a.version(topics::TOPIC_VERSION);
  a.episode_id("ep-1");
  a.step(4);
  a.method("perturbation");
  a.score(0.02);
  a.threshold(0.012);
  a.alpha(0.1);
  a.max_steps(220);
  topic_seed(dir, "failure_alert", 3, a);

  topic_seed(dir, "episode_start", 4, qualm::test::episode_event("robot-1", "ep-1"));
  auto end = qualm::test::episode_event("robot-1", "ep-1", topics::EPISODE_END);
  end.outcome(topics::OUTCOME_FAILURE);
  end.length(120);
  end.step(120);
  end.reason("timeout");
  topic_seed(dir, "episode_end", 4, end);

  topics::ServiceStatus s;
  s.service_id("uncertainty/robot-1");
  s.version(topics::TOPIC_VERSION);
  s.received(10);
  s.published(9);
  topics::DropCount d;
  d.reason("non_finite");
  d.count(1);
  s.dropped({d});
  s.state("degraded");
  s.detail("no threshold");
  s.robots({"robot-1"});
  topic_seed(dir, "service_status", 5, s);

  const fs::path tmp = fs::temp_directory_path() / "qualm-fuzz-seed.qvla";
  qualm::testing::tiny_model().save(tmp.string(), {{"note", "fuzz seed"}});
  std::ifstream in(tmp, std::ios::binary);
  write(dir / "fuzz_weights" / "tiny.qvla",
        std::string(std::istreambuf_iterator<char>(in), std::istreambuf_iterator<char>()));
  fs::remove(tmp);
  return 0;
}
