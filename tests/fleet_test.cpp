// End to end over DDS: two simulated robots, 3 episodes each, a policy service with a
// small random model, the uncertainty service and the storage service, all in this
// process on the test's own domain. Every episode and step lands in SQLite exactly
// once, and the stored scores equal qualm::uq recomputed from the stored chunks.
#include "services/policy/policy_service.hpp"
#include "services/robot/robot_service.hpp"
#include "services/storage/storage_service.hpp"
#include "services/uncertainty/service.hpp"
#include "storage/query.hpp"
#include "tests/tiny_model.hpp"
#include "uq/uncertainty.hpp"

#include <gtest/gtest.h>

#include <cmath>
#include <cstdlib>
#include <filesystem>
#include <fstream>
#include <thread>

namespace qualm {
namespace {

namespace fs = std::filesystem;

model::Weights tiny_model() { return testing::tiny_model(11); }

dds::ParticipantOptions options(int domain, const std::string& name) {
  dds::ParticipantOptions o;
  o.domain_id = domain;
  o.name = name;
  return o;
}

TEST(PolicyConfig, RobotConfigFileOverridesDefaultsPerRobotAndNamesBadValues) {
  const fs::path path =
      fs::temp_directory_path() / ("qualm-robot-config-" + std::to_string(::getpid()) + ".json");
  const auto load = [&](const std::string& text) {
    std::ofstream(path) << text;
    policy::PolicyConfig c;
    c.defaults.query.start_noise_scale = model::kDeployedStartNoise;
    policy::load_robot_config(path.string(), c);
    return c;
  };
  const auto c = load(R"({"defaults": {"K": 3, "start_noise": 0.3},
                          "robots": {"robot-1": {"start_noise": 1.0}, "robot-2": {"K": 2}}})");
  EXPECT_EQ(c.defaults.query.K, 3);
  EXPECT_FLOAT_EQ(c.defaults.query.start_noise_scale, 0.3f);
  EXPECT_FLOAT_EQ(c.per_robot.at("robot-1").query.start_noise_scale, 1.0f);
  EXPECT_EQ(c.per_robot.at("robot-1").query.K, 3);  // the file's defaults carry over
  EXPECT_FLOAT_EQ(c.per_robot.at("robot-2").query.start_noise_scale, 0.3f);
  EXPECT_EQ(c.per_robot.at("robot-2").query.K, 2);
  try {
    load(R"({"robots": {"robot-3": {"start_noise": -1}}})");
    ADD_FAILURE() << "a negative start noise was accepted";
  } catch (const std::runtime_error& e) {
    EXPECT_NE(std::string(e.what()).find("robots.robot-3.start_noise"), std::string::npos)
        << e.what();
  }
  fs::remove(path);
}

TEST(Fleet, TwoRobotsThreeEpisodesEachLandInSqliteOnceWithMatchingScores) {
  constexpr int kDomain = 74;
  const fs::path dir = fs::temp_directory_path() / ("qualm-fleet-" + std::to_string(::getpid()));
  fs::remove_all(dir);
  fs::create_directories(dir);
  const std::string db = (dir / "fleet.db").string();
  const auto weights = tiny_model();
  const char* src = std::getenv("QUALM_SOURCE_DIR");
  sim::SceneLibrary library(std::string(src ? src : ".") + "/scenes");

  {
    dds::Participant p_storage(options(kDomain, "storage"));
    storage_service::StorageConfig sc;
    sc.db_path = db;
    sc.frame_every = 4;
    storage_service::StorageService storage(p_storage, sc);
    std::thread storage_thread([&] { storage.run(); });

    dds::Participant p_unc(options(kDomain, "uncertainty"));
    uncertainty::ServiceConfig uc;
    uc.tracker.perturbation_threshold = 0.0;  // any disagreement alerts: at the first query
    uncertainty::UncertaintyService unc(p_unc, uc);
    std::thread unc_thread([&] { unc.run(); });

    dds::Participant p_policy(options(kDomain, "policy"));
    policy::PolicyConfig pc;
    pc.model_id = "tiny";
    pc.defaults.query.K = 3;
    policy::PolicyService pol(p_policy, weights, pc);
    std::thread policy_thread([&] { pol.run(); });

    std::vector<std::vector<robot::EpisodeSummary>> done(2);
    std::vector<std::thread> robots;
    std::vector<std::unique_ptr<dds::Participant>> robot_participants;
    for (int r = 0; r < 2; ++r) {
      robot_participants.push_back(
          std::make_unique<dds::Participant>(options(kDomain, "robot-" + std::to_string(r))));
    }
    for (int r = 0; r < 2; ++r) {
      robots.emplace_back([&, r] {
        robot::RobotConfig rc;
        rc.robot_id = "robot-" + std::to_string(r + 1);
        rc.answer_timeout = std::chrono::seconds(30);  // a loaded CI machine must not abort
        rc.schedule = robot::make_schedule(library, {"spatial"}, 3, 100 + 10 * r);
        robot::RobotService robot(*robot_participants[r], library, rc);
        done[r] = robot.run();
      });
    }
    for (auto& t : robots) t.join();
    robot_participants.clear();  // waits for acknowledgments of the last end events
    // Generous settling time: the last uncertainty samples and alerts of a loaded machine
    // (ctest runs suites in parallel) must reach storage before it stops.
    std::this_thread::sleep_for(std::chrono::milliseconds(1500));
    pol.stop();
    unc.stop();
    policy_thread.join();
    unc_thread.join();
    std::this_thread::sleep_for(std::chrono::milliseconds(1000));
    storage.stop();
    storage_thread.join();
    for (const auto& list : done) {
      ASSERT_EQ(list.size(), 3u);
      for (const auto& e : list) EXPECT_NE(e.outcome, topics::OUTCOME_ABORTED) << e.reason;
    }
  }

  auto reader = storage::EpisodeReader::open(db);
  ASSERT_TRUE(reader.ok()) << reader.status().message();
  storage::EpisodeFilter all;
  all.limit = 100;
  const auto episodes = reader.value()->episodes(all).value();
  ASSERT_EQ(episodes.size(), 6u);
  for (const auto& row : episodes) {
    EXPECT_NE(row.outcome, "running");
    const auto d = reader.value()->episode(row.episode_id).value();
    // One step per policy query: length / 4 rounded up, every query index once.
    const int expected_queries = (row.length + 3) / 4;
    EXPECT_EQ(int(d.steps.size()), expected_queries) << row.episode_id;
    EXPECT_EQ(row.missing_queries, 0);
    // Scores recomputed from the stored chunks.
    auto chunks = reader.value()->database().prepare(
        "SELECT step, perturbed, sampled, samples, horizon, action_dim FROM chunks "
        "WHERE episode_id = ?1 ORDER BY step");
    chunks.bind(1, row.episode_id);
    std::vector<double> u_pert, u_samp;
    std::vector<int> steps;
    while (chunks.step()) {
      const uq::ChunkShape shape{int(chunks.int64(3)), int(chunks.int64(4)), int(chunks.int64(5))};
      u_pert.push_back(uq::chunk_disagreement(chunks.floats(1), shape));
      u_samp.push_back(uq::chunk_disagreement(chunks.floats(2), shape));
      steps.push_back(int(chunks.int64(0)));
    }
    ASSERT_EQ(u_pert.size(), d.steps.size());
    const auto w_pert = uq::windowed_scores(u_pert, 5);
    for (std::size_t i = 0; i < d.steps.size(); ++i) {
      EXPECT_EQ(d.steps[i].step, steps[i]);
      EXPECT_NEAR(d.steps[i].u_perturbation, u_pert[i], 1e-9);
      EXPECT_NEAR(d.steps[i].u_sampling, u_samp[i], 1e-9);
      EXPECT_NEAR(d.steps[i].window_perturbation, w_pert[i], 1e-9);
    }
    EXPECT_NEAR(row.score_perturbation, uq::episode_score(w_pert), 1e-9);
    EXPECT_NEAR(row.early_perturbation, uq::early_episode_score(w_pert, steps, row.max_steps),
                1e-9);
    EXPECT_TRUE(row.alerted) << "score " << row.score_perturbation;
    EXPECT_EQ(row.first_alert_step, 0);
    EXPECT_FALSE(d.frame_steps.empty());
  }
  fs::remove_all(dir);
}

}  // namespace
}  // namespace qualm
