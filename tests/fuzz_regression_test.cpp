// Inputs the fuzz targets (fuzz/, docs/fuzzing.md) found to break Qualm, each kept as a
// test of the fix. The crashing inputs themselves are in fuzz/corpus/<target>/.
#include "model/weights.hpp"
#include "services/common/robot_config.hpp"
#include "services/common/validate.hpp"
#include "services/dashboard/dds_bridge.hpp"
#include "services/dashboard/live.hpp"
#include "sim/scene.hpp"
#include "tests/topic_samples.hpp"
#include "tools/qualm/episode_filter.hpp"
#include "uq/calibration.hpp"

#include <gtest/gtest.h>

#include <cstring>
#include <filesystem>
#include <fstream>
#include <random>

namespace {

namespace fs = std::filesystem;
namespace topics = qualm::topics;

// A directory of its own under $TMPDIR, removed with the test.
struct TempDir {
  fs::path path;
  TempDir() {
    std::random_device rd;
    path = fs::temp_directory_path() / ("qualm-fuzz-regression-" + std::to_string(rd()));
    fs::create_directories(path);
  }
  ~TempDir() { fs::remove_all(path); }
  fs::path write(const std::string& name, const std::string& text) const {
    std::ofstream(path / name, std::ios::binary) << text;
    return path / name;
  }
};

// A weights file around `header` and `data_bytes` zero bytes, with its checksum.
std::string tensor_file(nlohmann::json header, std::size_t data_bytes) {
  header["data_bytes"] = data_bytes;
  const std::string h = header.dump();
  std::string file = "QUALMVLA";
  const std::uint32_t version = qualm::model::kWeightsVersion;
  const std::uint64_t length = h.size();
  file.append(reinterpret_cast<const char*>(&version), 4);
  file.append(reinterpret_cast<const char*>(&length), 8);
  file += h + std::string(data_bytes, '\0');
  std::uint64_t sum = 0xcbf29ce484222325ULL;  // FNV-1a, as model/weights.cpp
  for (const unsigned char c : file) sum = (sum ^ c) * 0x100000001b3ULL;
  file.append(reinterpret_cast<const char*>(&sum), 8);
  return file;
}

nlohmann::json one_tensor(nlohmann::json shape) {
  return {{"kind", "test"}, {"tensors", {{{"name", "t"}, {"shape", shape}, {"offset", 0}}}}};
}

// fuzz_weights: a tensor's element count was multiplied in int64 without a bound, so a
// shape like [65536, 65536, 65536, 65536] overflowed (undefined; in practice it wrapped to
// 0 elements and the tensor passed the bounds check).
TEST(FuzzRegression, WeightsRefuseAShapeWhoseSizeOverflows) {
  qualm::model::AlignedVector<float> data;
  const auto file = tensor_file(one_tensor({65536, 65536, 65536, 65536}), 16);
  EXPECT_THROW(qualm::model::parse_tensor_file("t.qvla", file, data), std::runtime_error);
  EXPECT_NO_THROW(
      qualm::model::parse_tensor_file("t.qvla", tensor_file(one_tensor({2, 2}), 16), data));
}

// fuzz_weights: a dimension, offset or data_bytes that was a JSON float was cast to an
// integer (undefined beyond the integer's range; 2.5 became 2).
TEST(FuzzRegression, WeightsRefuseAFloatDimension) {
  qualm::model::AlignedVector<float> data;
  EXPECT_THROW(qualm::model::parse_tensor_file("t.qvla", tensor_file(one_tensor({2.5}), 8), data),
               std::runtime_error);
  EXPECT_THROW(qualm::model::parse_tensor_file("t.qvla", tensor_file(one_tensor({1e10}), 8), data),
               std::runtime_error);
}

// fuzz_weights: a model config's integers were cast from JSON floats (undefined beyond
// int's range), and image_size or width so large that the layout's int products
// (patches per camera, 3 * width) overflowed passed validate().
TEST(FuzzRegression, ModelConfigRefusesFloatsAndSizesThatOverflow) {
  EXPECT_THROW((nlohmann::json{{"layers", 2.5}}.get<qualm::model::ModelConfig>()),
               std::runtime_error);
  EXPECT_THROW((nlohmann::json{{"layers", 2.5e10}}.get<qualm::model::ModelConfig>()),
               std::runtime_error);
  EXPECT_EQ((nlohmann::json{{"layers", 3.0}}.get<qualm::model::ModelConfig>().layers), 3);
  qualm::model::ModelConfig c;
  c.image_size = 1 << 30;
  c.patch = 1;
  EXPECT_THROW(c.validate(), std::runtime_error);
  c = {};
  c.width = 1 << 30;
  EXPECT_THROW(c.validate(), std::runtime_error);
  EXPECT_NO_THROW(qualm::model::ModelConfig{}.validate());
}

// fuzz_calibration: K and window were cast from any JSON number (a float beyond int's
// range is undefined; 4294967297 became 1, 2.5 became 2).
TEST(FuzzRegression, CalibrationRefusesANonIntegerK) {
  TempDir dir;
  for (const char* k : {"4294967297", "2.5", "1e10"}) {
    const auto path = dir.write("c.json", std::string(R"({"format": "qualm-calibration",
        "version": 1, "thresholds": [{"method": "perturbation", "K": )") +
                                              k + R"(, "alpha": 0.1, "delta": 0.01}]})");
    EXPECT_THROW(qualm::uq::load_calibration(path.string()), std::runtime_error) << k;
  }
}

// fuzz_robot_config: the same cast in the robot config file (4294967298 became K = 2).
TEST(FuzzRegression, RobotConfigRefusesANonIntegerK) {
  TempDir dir;
  for (const char* k : {"4294967298", "2.5", "1e10"}) {
    const auto path = dir.write("r.json", std::string(R"({"defaults": {"K": )") + k + "}}");
    EXPECT_THROW(qualm::dds::read_robot_config(path.string()), std::runtime_error) << k;
  }
  const auto path = dir.write("r.json", R"({"defaults": {"K": 2}})");
  EXPECT_EQ(qualm::dds::read_robot_config(path.string()).defaults.samples, 2);
}

// fuzz_scenes: a suite's max_steps was cast to int before its range check (undefined for
// 1e10; refused on x86 only because the cast happens to give INT_MIN there).
TEST(FuzzRegression, SceneRefusesMaxStepsBeyondInt) {
  TempDir dir;
  for (const auto& e : fs::directory_iterator(qualm::sim::default_scene_directory()))
    fs::copy_file(e.path(), dir.path / e.path().filename());
  const fs::path goal = dir.path / "suite_goal.json";
  nlohmann::json j = nlohmann::json::parse(std::ifstream(goal));
  j["max_steps"] = 1e10;
  std::ofstream(goal) << j.dump();
  EXPECT_THROW(qualm::sim::SceneLibrary{dir.path.string()}, std::runtime_error);
}

// fuzz_topics: an EpisodeEvent end without an outcome (OUTCOME_NONE, which the validator
// accepts) became {"outcome": null}, and FleetState::on_episode threw on it, so the
// dashboard never showed that episode's end.
TEST(FuzzRegression, DashboardTakesAnEpisodeEndWithoutOutcome) {
  qualm::dashboard::FleetState fleet;
  fleet.on_episode(qualm::dashboard::to_json(qualm::test::episode_event("robot-1", "ep-1")));
  auto end = qualm::test::episode_event("robot-1", "ep-1", topics::EPISODE_END);
  end.outcome(topics::OUTCOME_NONE);
  ASSERT_EQ(qualm::dds::validate(end), std::nullopt);
  const auto j = qualm::dashboard::to_json(end);
  ASSERT_TRUE(j.at("outcome").is_null());
  EXPECT_NO_THROW(fleet.on_episode(j));
  const auto robot = fleet.snapshot().at("robot-1");
  EXPECT_FALSE(robot.at("running").get<bool>());
  EXPECT_TRUE(robot.at("outcome").is_null());
}

// fuzz_episode_filter: `qualm query episodes` took any --outcome and --score-method (the
// query then refused them) and any 64-bit --since-ns / --until-ns, which the database's
// int64 turned negative: --until-ns 18446744073709551615 matched no episode at all.
TEST(FuzzRegression, EpisodeFilterFlagsRefuseWhatTheQueryCannotRun) {
  auto parse = [](std::vector<std::string> args) {
    CLI::App app("qualm query episodes");
    qualm::tools::EpisodeFilterFlags flags;
    qualm::tools::add_episode_filter_flags(app, flags);
    args.insert(args.begin(), "episodes");
    std::vector<const char*> argv;
    for (const auto& a : args) argv.push_back(a.c_str());
    app.parse(int(argv.size()), argv.data());
    return flags.resolved();
  };
  EXPECT_THROW(parse({"--until-ns", "18446744073709551615"}), CLI::ValidationError);
  EXPECT_THROW(parse({"--since-ns", "9223372036854775808"}), CLI::ValidationError);
  EXPECT_THROW(parse({"--outcome", "ftil-ns"}), CLI::ValidationError);
  EXPECT_THROW(parse({"--score-method", "bogus"}), CLI::ValidationError);
  const auto f = parse(
      {"--until-ns", "9223372036854775807", "--outcome", "failure", "--score-method", "sampling"});
  EXPECT_EQ(f.until_ns, std::uint64_t(INT64_MAX));
  EXPECT_EQ(f.outcome, "failure");
}

}  // namespace
