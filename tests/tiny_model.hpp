// A small randomly initialised reference VLA for tests that need a real model quickly
// (rollouts, services), not a capable one.
#pragma once

#include "model/weights.hpp"

#include <string>

namespace qualm::testing {

inline model::Weights tiny_model(std::uint64_t seed = 3,
                                 const std::string& instruction = "pick up the black can") {
  model::ModelConfig c;
  c.patch = 16;
  c.width = 16;
  c.layers = 2;
  c.heads = 2;
  c.mlp = 32;
  c.head_layers = 1;
  c.head_mlp = 32;
  c.time_dim = 8;
  c.flow_steps = 2;
  return model::Weights::init(c, model::Vocabulary::build({instruction}), seed);
}

}  // namespace qualm::testing
