// qualm-camera-bridge against the real services: the test writes a short MJPG video with
// OpenCV, starts qualm-policy (the deployed model) and qualm-uncertainty (its calibration)
// as child processes on a private DDS domain, runs the bridge on the video, and checks
// that it printed one policy output per frame and the uncertainty scores of its episode.
#include "tests/child_process.hpp"

#include <gtest/gtest.h>
#include <opencv2/core.hpp>
#include <opencv2/imgproc.hpp>
#include <opencv2/videoio.hpp>

#include <filesystem>
#include <regex>

namespace qualm {
namespace {

namespace fs = std::filesystem;
using namespace std::chrono_literals;
using test::ChildProcess;

constexpr int kDomain = 80;
constexpr int kFrames = 36;

struct TempDir {
  TempDir() {
    std::string pattern = (fs::temp_directory_path() / "qualm-bridge-test.XXXXXX").string();
    path = mkdtemp(pattern.data());
  }
  ~TempDir() { fs::remove_all(path); }
  fs::path path;
};

// A moving coloured square on a grey table, 4:3 like a webcam, so the bridge's centre
// crop and resize run on a non-square frame.
void write_video(const std::string& file) {
  cv::VideoWriter writer(file, cv::VideoWriter::fourcc('M', 'J', 'P', 'G'), 20.0,
                         cv::Size(160, 120));
  ASSERT_TRUE(writer.isOpened()) << "OpenCV cannot write MJPG to " << file;
  for (int i = 0; i < kFrames; ++i) {
    cv::Mat frame(120, 160, CV_8UC3, cv::Scalar(128, 128, 128));
    cv::rectangle(frame, cv::Rect(40 + i * 2, 50, 24, 24), cv::Scalar(30, 30, 220), cv::FILLED);
    writer.write(frame);
  }
}

int count_matches(const std::string& text, const std::regex& line) {
  int n = 0;
  for (auto it = std::sregex_iterator(text.begin(), text.end(), line); it != std::sregex_iterator();
       ++it)
    ++n;
  return n;
}

TEST(CameraBridge, PrintsThePolicyOutputsAndScoresOfAVideoEpisode) {
  TempDir dir;
  const std::string video = (dir.path / "table.avi").string();
  write_video(video);
  const std::string models = std::string(QUALM_SOURCE_TREE) + "/models/";
  ChildProcess::Options options;
  options.env = test::environment_without({"QUALM_DOMAIN", "QUALM_DISCOVERY_SERVER"});
  options.env.push_back("QUALM_DOMAIN=" + std::to_string(kDomain));

  options.log = (dir.path / "policy.log").string();
  ChildProcess policy(
      {QUALM_POLICY_BINARY, "--model", models + "flow-kp3.qvla", "--log-level", "warn"}, options);
  options.log = (dir.path / "uncertainty.log").string();
  ChildProcess uncertainty({QUALM_UNCERTAINTY_BINARY, "--calibration",
                            models + "flow-kp3.calibration.json", "--log-level", "warn"},
                           options);
  options.log = (dir.path / "bridge.log").string();
  ChildProcess bridge({QUALM_CAMERA_BRIDGE_BINARY, "--video", video, "--robot-id", "bridge-test",
                       "--seed", "7", "--instruction", "put the red cube in the bowl"},
                      options);
  const auto code = bridge.wait(60s);
  const std::string out = bridge.output();
  ASSERT_TRUE(code.has_value()) << "the bridge did not finish in 60 s:\n" << out;
  EXPECT_EQ(*code, 0) << out << "\npolicy:\n" << policy.output();

  // One answer per frame: step 0, 4, 8, ... (open loop 4), the model's id and head, the
  // first action's 7 values and the inference time.
  const std::regex output_line(
      R"(step +\d+  policy flow-kp3 \(flow, K=5\)  action\[0\] \[(?:[+-]\d+\.\d{3} ?){7}\]  inference \d+\.\d ms)");
  EXPECT_EQ(count_matches(out, output_line), kFrames) << out;
  EXPECT_NE(out.find("step  140  policy"), std::string::npos) << out;  // the last frame's query
  EXPECT_GE(count_matches(out, std::regex(R"(step +\d+  uncertainty  U_pert \d\.\d{5})")), 1)
      << out << "\nuncertainty:\n"
      << uncertainty.output();
  EXPECT_NE(out.find("ended after 144 steps (the video ended): 36 policy outputs"),
            std::string::npos)
      << out;

  EXPECT_EQ(policy.stop(SIGINT, 10s), 0) << policy.output();
  EXPECT_EQ(uncertainty.stop(SIGINT, 10s), 0) << uncertainty.output();
}

TEST(CameraBridge, RefusesAFileThatIsNotAVideo) {
  TempDir dir;
  const std::string file = (dir.path / "not-a-video.avi").string();
  std::ofstream(file) << "hello\n";
  ChildProcess::Options options;
  options.env = test::environment_without({"QUALM_DOMAIN"});
  options.env.push_back("QUALM_DOMAIN=" + std::to_string(kDomain));
  options.log = (dir.path / "bridge.log").string();
  ChildProcess bridge({QUALM_CAMERA_BRIDGE_BINARY, "--video", file}, options);
  const auto code = bridge.wait(30s);
  ASSERT_TRUE(code.has_value());
  EXPECT_EQ(*code, 1);
  EXPECT_NE(bridge.output().find("cannot open the main video"), std::string::npos)
      << bridge.output();
}

}  // namespace
}  // namespace qualm
