// Tests of qualm::demos, the dataset file format (docs/dataset.md): write, reopen and
// resume, read back bit for bit (waypoints or not), and a truncated or foreign file
// refused with the demo and byte offset named. No simulator: the demos are made up.
#include "demos/dataset.hpp"

#include <gtest/gtest.h>

#include <array>
#include <filesystem>
#include <fstream>
#include <random>
#include <stdexcept>
#include <string>
#include <vector>

namespace qualm::demos {
namespace {

namespace fs = std::filesystem;

// A fresh temporary directory, removed at the end of the test.
struct TempDir {
  fs::path path;
  TempDir() {
    std::random_device rd;
    path = fs::temp_directory_path() / ("qualm_demos_test_" + std::to_string(rd()));
    fs::create_directories(path);
  }
  ~TempDir() { fs::remove_all(path); }
};

Demo small_demo(int steps) {
  Demo d;
  d.suite = "goal";
  d.task = 3;
  d.seed = 42;
  d.instruction = "put the green block in the basket";
  d.image_width = 8;
  d.image_height = 6;
  d.success = true;
  std::mt19937 rng(1);
  for (int s = 0; s < steps; ++s) {
    DemoStep st;
    st.agentview.resize(8 * 6 * 3);
    st.wrist.resize(8 * 6 * 3);
    for (auto& p : st.agentview) p = static_cast<std::uint8_t>(rng());
    for (auto& p : st.wrist) p = static_cast<std::uint8_t>(rng());
    for (int i = 0; i < 8; ++i) st.proprio[i] = 0.1f * i + s;
    for (int i = 0; i < 7; ++i) st.action[i] = -0.5f + 0.1f * i;
    for (int i = 0; i < 3; ++i) st.waypoint[i] = 0.01f * (i + 1) - 0.002f * s;
    d.steps.push_back(st);
  }
  return d;
}

TEST(Dataset, RoundTripsResumesAndReportsCorruption) {
  TempDir dir;
  std::string path = (dir.path / "demos.qds").string();
  Demo d = small_demo(5);
  {
    DatasetWriter w(path, 8, 6);
    w.append(d);
    Demo d2 = d;
    d2.seed = 43;
    d2.has_waypoints = true;
    w.append(d2);
    EXPECT_EQ(w.size(), 2);
  }
  {
    DatasetWriter w(path, 8, 6);  // reopen: resumable
    EXPECT_EQ(w.size(), 2);
    EXPECT_TRUE(w.contains("goal", 3, 42));
    EXPECT_TRUE(w.contains("goal", 3, 43));
    EXPECT_FALSE(w.contains("goal", 3, 44));
  }
  EXPECT_THROW(DatasetWriter(path, 16, 16), std::runtime_error);  // other image size
  std::vector<Demo> back = read_dataset(path);
  ASSERT_EQ(back.size(), 2u);
  EXPECT_EQ(back[0].instruction, d.instruction);
  EXPECT_EQ(back[1].seed, 43u);
  ASSERT_EQ(back[0].steps.size(), 5u);
  for (int s = 0; s < 5; ++s) {
    EXPECT_EQ(back[0].steps[s].agentview, d.steps[s].agentview);
    EXPECT_EQ(back[0].steps[s].wrist, d.steps[s].wrist);
    EXPECT_EQ(back[0].steps[s].proprio, d.steps[s].proprio);
    EXPECT_EQ(back[0].steps[s].action, d.steps[s].action);
    // Demo 0 was written without waypoints (as older files are): zeros; demo 1 with.
    EXPECT_EQ(back[0].steps[s].waypoint, (std::array<float, 3>{}));
    EXPECT_EQ(back[1].steps[s].waypoint, d.steps[s].waypoint);
  }
  EXPECT_FALSE(back[0].has_waypoints);
  EXPECT_TRUE(back[1].has_waypoints);
  // Cut the file inside the second demo: the reader names demo 1 and an offset; a writer
  // reopening it drops the partial demo and keeps the first.
  auto full = fs::file_size(path);
  fs::resize_file(path, full - 10);
  try {
    read_dataset(path);
    FAIL() << "read a truncated dataset";
  } catch (const std::runtime_error& e) {
    std::string msg = e.what();
    EXPECT_NE(msg.find("demo 1"), std::string::npos) << msg;
    EXPECT_NE(msg.find("offset"), std::string::npos) << msg;
  }
  {
    DatasetWriter w(path, 8, 6);
    EXPECT_EQ(w.size(), 1);
  }
  EXPECT_EQ(read_dataset(path).size(), 1u);
  std::ofstream(dir.path / "junk.qds") << "not a dataset at all";
  EXPECT_THROW(read_dataset((dir.path / "junk.qds").string()), std::runtime_error);
}

}  // namespace
}  // namespace qualm::demos
