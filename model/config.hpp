// The model's configuration, vocabulary and parameter layout.
#pragma once

#include <nlohmann/json_fwd.hpp>

#include <array>
#include <cstdint>
#include <map>
#include <string>
#include <vector>

namespace qualm::model {

/// Geometry of the keypoint stem's two convolutions (ModelConfig::keypoints).
struct StemConv {
  int k, stride, pad;
};
inline constexpr StemConv kStemConv1{4, 4, 0};  // S → S/4: a 4-pixel patch embedding
inline constexpr StemConv kStemConv2{3, 1, 1};  // S/4 → S/4

/// Architecture of the reference VLA (docs/model.md). Defaults are the design's defaults;
/// the shipped models' values are in their model cards (models/*.md).
struct ModelConfig {
  int image_size = 64;  // square camera images, pixels
  int patch = 8;        // patch side (8 → 64 tokens per camera, 16 → 16)
  int cameras = 2;      // agentview, wrist
  int width = 128;      // D: backbone and head width
  int layers = 4;       // backbone blocks
  int heads = 4;        // attention heads (backbone and action heads)
  int mlp = 512;        // F: backbone MLP hidden size (the perturbation site's width)
  int max_words = 16;   // instruction tokens (padded with <pad>, truncated beyond)
  int proprio_dim = 8;
  int action_dim = 7;   // d
  int horizon = 8;      // H: action chunk length
  int head_layers = 2;  // blocks in each action head
  int head_mlp = 256;   // MLP hidden size in the heads
  int time_dim = 32;    // sinusoidal features of the flow time
  int flow_steps = 10;  // Euler steps at inference
  // Keypoint stem (0 = off, as in the default models): per camera, conv 4×4 stride 4
  // (3 → stem_channels) · GELU · conv 3×3 (→ keypoints) · spatial softmax over the
  // S/4 × S/4 maps gives `keypoints` expected (x, y) positions, which a per-camera linear
  // turns into one extra token. Why: patch tokens carry an object's position at patch
  // resolution (16 px of a 64 px image), and the patch-16 policy grasped beside the
  // object (models/flow.md, models/flow-kp.md).
  int keypoints = 0;
  int stem_channels = 16;
  bool flow_head = true;
  bool l1_head = true;
  // Auxiliary waypoint head (training signal only, unused by queries): a linear map from
  // the proprio token's final backbone state to the expert's waypoint relative to the
  // TCP (model/trainer.hpp). It makes the backbone locate the target object at every
  // distance, where the action labels, saturated at full speed, only care near it.
  bool waypoint_head = false;
  std::array<float, 8> proprio_mean{};  // normalisation, from the training set
  std::array<float, 8> proprio_std{1, 1, 1, 1, 1, 1, 1, 1};

  int patches_per_camera() const { return (image_size / patch) * (image_size / patch); }
  int patch_dim() const { return patch * patch * 3; }
  /// Keypoint tokens per sequence: one per camera with the stem, else none.
  int keypoint_tokens() const { return keypoints > 0 ? cameras : 0; }
  /// Backbone tokens per sequence: camera patches, keypoint tokens, instruction words, one
  /// proprio token.
  int tokens() const { return cameras * patches_per_camera() + keypoint_tokens() + max_words + 1; }
  /// Throws std::runtime_error naming the first inconsistent field.
  void validate() const;
};

void to_json(nlohmann::json& j, const ModelConfig& c);
void from_json(const nlohmann::json& j, ModelConfig& c);

/// Word vocabulary built from training instructions. Id 0 is <pad>, id 1 is <unk>; words
/// are lower-cased runs of letters and digits.
class Vocabulary {
 public:
  static constexpr std::int32_t kPad = 0;
  static constexpr std::int32_t kUnk = 1;

  Vocabulary();  // just <pad> and <unk>
  static Vocabulary build(const std::vector<std::string>& instructions);
  static std::vector<std::string> split_words(const std::string& text);

  std::int32_t id(const std::string& word) const;  // kUnk when unknown
  /// Token ids of an instruction, padded with kPad or truncated to `length`.
  std::vector<std::int32_t> encode(const std::string& instruction, int length) const;
  int size() const { return static_cast<int>(words_.size()); }
  const std::vector<std::string>& words() const { return words_; }
  static Vocabulary from_words(std::vector<std::string> words);  // throws if malformed

 private:
  std::vector<std::string> words_;
  std::map<std::string, std::int32_t> index_;
};

/// One named parameter tensor in the flat parameter buffer.
struct TensorInfo {
  std::string name;
  std::vector<int> shape;
  std::int64_t offset = 0;  // in floats, from the start of the buffer
  std::int64_t size() const {
    std::int64_t n = 1;
    for (int s : shape) n *= s;
    return n;
  }
};

/// The parameter tensors a configuration implies, in file order (deterministic).
std::vector<TensorInfo> parameter_layout(const ModelConfig& config, int vocab_size);

}  // namespace qualm::model
