// Inputs the fuzz targets (fuzz/, docs/fuzzing.md) found to break Qualm, each kept as a
// test of the fix. The crashing inputs themselves are in fuzz/corpus/<target>/.
#include "services/common/validate.hpp"
#include "services/dashboard/dds_bridge.hpp"
#include "services/dashboard/live.hpp"
#include "tests/topic_samples.hpp"

#include <gtest/gtest.h>

namespace {

namespace topics = qualm::topics;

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

}  // namespace
