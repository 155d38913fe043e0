// Topic samples the service tests send in place of a robot and its policy service: episode
// events and policy outputs whose chunks have a chosen spread, so each test states what it
// varies (the spread, the sample count, the step) and not how a sample is filled in.
#pragma once

#include "services/common/topics.hpp"

#include <cstdint>
#include <random>
#include <string>

namespace qualm::test {

/// An episode event of `phase` ("goal" suite), stamped now.
inline topics::EpisodeEvent episode_event(const std::string& robot, const std::string& episode,
                                          topics::EpisodePhase phase = topics::EPISODE_START,
                                          std::uint32_t max_steps = 220) {
  topics::EpisodeEvent e;
  e.robot_id(robot);
  e.version(topics::TOPIC_VERSION);
  e.episode_id(episode);
  e.phase(phase);
  e.suite("goal");
  e.max_steps(max_steps);
  e.stamp_ns(dds::now_ns());
  return e;
}

/// How a policy output's chunks are filled: every nominal value is `nominal`; perturbed
/// and sampled values are `nominal` plus N(0, 1) noise scaled by their spread. A sampled
/// spread < 0 sends no sampled chunks (as the L1 head does).
struct ChunkSpread {
  float nominal = 0.f;
  float perturbed = 0.1f;
  float sampled = -1.f;
};

/// A policy output with `samples` perturbed (and sampled) chunks of H = 8 actions of
/// dimension 7, stamped now. `rng` draws the noise.
inline topics::PolicyOutput policy_output(const std::string& robot, const std::string& episode,
                                          std::uint32_t step, int samples, ChunkSpread spread,
                                          std::mt19937_64& rng, const std::string& head = "flow") {
  constexpr int kHorizon = 8, kActionDim = 7;
  const std::size_t chunks = std::size_t(samples) * kHorizon * kActionDim;
  std::normal_distribution<float> noise(0.f, 1.f);
  topics::PolicyOutput o;
  o.robot_id(robot);
  o.version(topics::TOPIC_VERSION);
  o.episode_id(episode);
  o.step(step);
  o.stamp_ns(dds::now_ns());
  o.model_id("test");
  o.head(head);
  o.horizon(kHorizon);
  o.action_dim(kActionDim);
  o.samples(std::uint16_t(samples));
  o.sigma(0.25f);
  o.nominal().assign(kHorizon * kActionDim, spread.nominal);
  o.perturbed().resize(chunks);
  for (auto& x : o.perturbed()) x = spread.nominal + spread.perturbed * noise(rng);
  if (spread.sampled >= 0) {
    o.sampled().resize(chunks);
    for (auto& x : o.sampled()) x = spread.nominal + spread.sampled * noise(rng);
  }
  return o;
}

}  // namespace qualm::test
