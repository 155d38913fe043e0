// Weights: the constant part of a model (MuJoCo's mjModel), and its file format.
//
// File format (little-endian), version 1:
//   [0, 8)    magic "QUALMVLA"
//   [8, 12)   u32 version
//   [12, 20)  u64 header length J
//   [20, 20+J) JSON header: {"kind", "config", "vocab", "tensors": [{name, shape, offset}],
//             "data_bytes", plus any "meta"}; offsets are bytes from the data start
//   [20+J, 20+J+data_bytes) float32 tensor data, in header order, contiguous
//   last 8    u64 FNV-1a checksum of every preceding byte
// The loader checks all of it and throws std::runtime_error naming the file, the tensor,
// the shape or the byte offset that is wrong; it never reads out of bounds.
#pragma once

#include "model/aligned.hpp"
#include "model/config.hpp"

#include <nlohmann/json.hpp>

#include <cstdint>
#include <string>
#include <string_view>
#include <vector>

namespace qualm::model {

/// A loaded or freshly initialised model. Immutable during inference: many InferenceStates
/// (one per robot) may read one Weights concurrently.
struct Weights {
  ModelConfig config;
  Vocabulary vocab;
  std::vector<TensorInfo> tensors;  // parameter_layout(config, vocab.size())
  AlignedVector<float> data;        // all parameters, flat, 64-byte aligned

  /// Random initialisation (GPT-2 style: N(0, 0.02), residual projections scaled by
  /// 1/sqrt(2·layers), LayerNorm gains 1, biases 0), seeded.
  static Weights init(const ModelConfig& config, const Vocabulary& vocab, std::uint64_t seed);
  /// Pointer to a named tensor's data; throws std::out_of_range if absent.
  const float* tensor(const std::string& name) const;
  float* tensor(const std::string& name);
  const TensorInfo& info(const std::string& name) const;
  std::int64_t parameter_count() const { return static_cast<std::int64_t>(data.size()); }
  /// The same model with only the chosen heads (e.g. the `flow` or `l1` variant of a
  /// jointly trained model): shared tensors are copied by name. Throws
  /// std::invalid_argument when asking for a head these weights lack.
  Weights with_heads(bool flow, bool l1) const;

  /// Writes the weights file (atomically: to path + ".tmp", then renamed).
  void save(const std::string& path, const nlohmann::json& meta = {}) const;
  /// Reads and fully validates a weights file. `meta`, if given, receives the header's
  /// "meta" object.
  static Weights load(const std::string& path, nlohmann::json* meta = nullptr);
  /// As load(), from a weights file's bytes already in memory; `path` names it in errors.
  static Weights from_bytes(const std::string& path, std::string_view bytes,
                            nlohmann::json* meta = nullptr);
};

/// The generic container under the weights file, also used for optimizer checkpoints.
/// `header` must hold "kind"; "tensors" and "data_bytes" are filled in by the writer.
void write_tensor_file(const std::string& path, nlohmann::json header,
                       const std::vector<TensorInfo>& tensors, const float* data);
/// Reads a tensor file: checks magic, version, header, tensor bounds and checksum.
/// Returns the header; `data` receives all floats.
nlohmann::json read_tensor_file(const std::string& path, AlignedVector<float>& data);
/// As read_tensor_file, from the file's bytes already in memory; `path` names it in errors.
nlohmann::json parse_tensor_file(const std::string& path, std::string_view bytes,
                                 AlignedVector<float>& data);

constexpr std::uint32_t kWeightsVersion = 1;

}  // namespace qualm::model
