#include "model/config.hpp"

#include "model/layers.hpp"

#include <nlohmann/json.hpp>

#include <cctype>
#include <climits>
#include <cmath>
#include <set>
#include <stdexcept>

namespace qualm::model {

void ModelConfig::validate() const {
  auto need = [](bool ok, const char* what) {
    if (!ok) throw std::runtime_error(std::string("model config: ") + what);
  };
  need(image_size > 0 && patch > 0 && image_size % patch == 0,
       "image_size must be a positive multiple of patch");
  // The bounds keep every size the layout multiplies (patches, 3 * width, ...) within int.
  need(image_size <= 4096, "image_size must be at most 4096");
  need(cameras >= 1 && cameras <= 4, "cameras must be 1..4");
  need(width > 0 && heads > 0 && width % heads == 0, "width must be a multiple of heads");
  need(width <= 65536, "width must be at most 65536");
  need(layers >= 1 && layers <= 64, "layers must be 1..64");
  need(mlp > 0 && head_mlp > 0, "mlp sizes must be positive");
  need(max_words >= 1 && max_words <= 256, "max_words must be 1..256");
  need(proprio_dim == 8, "proprio_dim must be 8 (demos::DemoStep)");
  need(action_dim == 7, "action_dim must be 7 (demos::DemoStep)");
  need(horizon >= 1 && horizon <= 64, "horizon must be 1..64");
  need(head_layers >= 1 && head_layers <= 16, "head_layers must be 1..16");
  need(time_dim >= 2 && time_dim % 2 == 0, "time_dim must be even");
  need(flow_steps >= 1, "flow_steps must be >= 1");
  need(keypoints >= 0 && keypoints <= kMaxKeypoints, "keypoints must be 0..256");
  need(keypoints == 0 || (stem_channels >= 1 && stem_channels <= 4096 && image_size % 4 == 0),
       "the keypoint stem needs stem_channels in 1..4096 and image_size a multiple of 4");
  need(flow_head || l1_head, "at least one head (flow_head or l1_head)");
  for (float s : proprio_std) need(s > 0, "proprio_std must be positive");
}

void to_json(nlohmann::json& j, const ModelConfig& c) {
  j = nlohmann::json{{"image_size", c.image_size},
                     {"patch", c.patch},
                     {"cameras", c.cameras},
                     {"width", c.width},
                     {"layers", c.layers},
                     {"heads", c.heads},
                     {"mlp", c.mlp},
                     {"max_words", c.max_words},
                     {"proprio_dim", c.proprio_dim},
                     {"action_dim", c.action_dim},
                     {"horizon", c.horizon},
                     {"head_layers", c.head_layers},
                     {"head_mlp", c.head_mlp},
                     {"time_dim", c.time_dim},
                     {"flow_steps", c.flow_steps},
                     {"keypoints", c.keypoints},
                     {"stem_channels", c.stem_channels},
                     {"flow_head", c.flow_head},
                     {"l1_head", c.l1_head},
                     {"waypoint_head", c.waypoint_head},
                     {"proprio_mean", c.proprio_mean},
                     {"proprio_std", c.proprio_std}};
}

void from_json(const nlohmann::json& j, ModelConfig& c) {
  ModelConfig d;
  auto get = [&](const char* k, auto& v) {
    if (!j.contains(k)) return;
    const auto& x = j.at(k);
    // nlohmann casts a float to int, undefined beyond int's range: take integral values only.
    if constexpr (std::is_same_v<std::decay_t<decltype(v)>, int>) {
      const double value = x.is_number() ? x.get<double>() : NAN;
      if (!(value == std::trunc(value) && value >= INT_MIN && value <= INT_MAX))
        throw std::runtime_error(std::string("model config: ") + k + " must be an integer, not " +
                                 x.dump());
    }
    x.get_to(v);
  };

  c = d;
  get("image_size", c.image_size);
  get("patch", c.patch);
  get("cameras", c.cameras);
  get("width", c.width);
  get("layers", c.layers);
  get("heads", c.heads);
  get("mlp", c.mlp);
  get("max_words", c.max_words);
  get("proprio_dim", c.proprio_dim);
  get("action_dim", c.action_dim);
  get("horizon", c.horizon);
  get("head_layers", c.head_layers);
  get("head_mlp", c.head_mlp);
  get("time_dim", c.time_dim);
  get("flow_steps", c.flow_steps);
  get("keypoints", c.keypoints);
  get("stem_channels", c.stem_channels);
  get("flow_head", c.flow_head);
  get("l1_head", c.l1_head);
  get("waypoint_head", c.waypoint_head);
  get("proprio_mean", c.proprio_mean);
  get("proprio_std", c.proprio_std);
}

// ---- vocabulary --------------------------------------------------------------------------
Vocabulary::Vocabulary() : words_{"<pad>", "<unk>"}, index_{{"<pad>", kPad}, {"<unk>", kUnk}} {}

std::vector<std::string> Vocabulary::split_words(const std::string& text) {
  std::vector<std::string> out;
  std::string cur;
  for (char ch : text) {
    const unsigned char c = static_cast<unsigned char>(ch);
    if (std::isalnum(c)) {
      cur.push_back(static_cast<char>(std::tolower(c)));
    } else if (!cur.empty()) {
      out.push_back(std::move(cur));
      cur.clear();
    }
  }
  if (!cur.empty()) out.push_back(std::move(cur));
  return out;
}

Vocabulary Vocabulary::build(const std::vector<std::string>& instructions) {
  std::set<std::string> words;  // sorted: the vocabulary does not depend on demo order
  for (const auto& s : instructions)
    for (auto& w : split_words(s)) words.insert(w);
  std::vector<std::string> list{"<pad>", "<unk>"};
  list.insert(list.end(), words.begin(), words.end());
  return from_words(std::move(list));
}

Vocabulary Vocabulary::from_words(std::vector<std::string> words) {
  if (words.size() < 2 || words[0] != "<pad>" || words[1] != "<unk>")
    throw std::runtime_error("vocabulary must start with <pad>, <unk>");
  Vocabulary v;
  v.words_ = std::move(words);
  v.index_.clear();
  for (std::size_t i = 0; i < v.words_.size(); ++i) {
    if (!v.index_.emplace(v.words_[i], static_cast<std::int32_t>(i)).second)
      throw std::runtime_error("vocabulary: duplicate word '" + v.words_[i] + "'");
  }
  return v;
}

std::int32_t Vocabulary::id(const std::string& word) const {
  auto it = index_.find(word);
  return it == index_.end() ? kUnk : it->second;
}

std::vector<std::int32_t> Vocabulary::encode(const std::string& instruction, int length) const {
  std::vector<std::int32_t> ids(length, kPad);
  auto words = split_words(instruction);
  for (int i = 0; i < length && i < static_cast<int>(words.size()); ++i) ids[i] = id(words[i]);
  return ids;
}

// ---- parameter layout --------------------------------------------------------------------
namespace {
struct LayoutBuilder {
  std::vector<TensorInfo> out;
  std::int64_t next = 0;
  void add(std::string name, std::vector<int> shape) {
    TensorInfo t{std::move(name), std::move(shape), next};
    next += t.size();
    out.push_back(std::move(t));
  }
  void linear(const std::string& p, int in, int o) {
    add(p + ".w", {in, o});
    add(p + ".b", {o});
  }
  void ln(const std::string& p, int D) {
    add(p + ".g", {D});
    add(p + ".b", {D});
  }
};

void head_layout(LayoutBuilder& L, const std::string& h, const ModelConfig& c) {
  const int D = c.width;
  for (int j = 0; j < c.head_layers; ++j) {
    const std::string p = h + "." + std::to_string(j);
    L.ln(p + ".ln1", D);
    L.linear(p + ".sa.qkv", D, 3 * D);
    L.linear(p + ".sa.proj", D, D);
    L.ln(p + ".ln2", D);
    L.linear(p + ".ca.q", D, D);
    L.linear(p + ".ca.kv", D, 2 * D);
    L.linear(p + ".ca.proj", D, D);
    L.ln(p + ".ln3", D);
    L.linear(p + ".mlp.fc1", D, c.head_mlp);
    L.linear(p + ".mlp.fc2", c.head_mlp, D);
  }
  L.ln(h + ".ln_f", D);
  L.linear(h + ".out", D, c.action_dim);
}
}  // namespace

std::vector<TensorInfo> parameter_layout(const ModelConfig& c, int vocab_size) {
  c.validate();
  LayoutBuilder L;
  const int D = c.width;
  L.linear("patch", c.patch_dim(), D);
  if (c.keypoints > 0) {
    L.linear("stem.conv1", kStemConv1.k * kStemConv1.k * 3, c.stem_channels);
    L.linear("stem.conv2", kStemConv2.k * kStemConv2.k * c.stem_channels, c.keypoints);
    for (int cam = 0; cam < c.cameras; ++cam)
      L.linear("stem.token." + std::to_string(cam), 2 * c.keypoints, D);
  }
  L.add("word.emb", {vocab_size, D});
  L.linear("proprio", c.proprio_dim, D);
  L.add("pos", {c.tokens(), D});
  for (int l = 0; l < c.layers; ++l) {
    const std::string p = "backbone." + std::to_string(l);
    L.ln(p + ".ln1", D);
    L.linear(p + ".attn.qkv", D, 3 * D);
    L.linear(p + ".attn.proj", D, D);
    L.ln(p + ".ln2", D);
    L.linear(p + ".mlp.fc1", D, c.mlp);
    L.linear(p + ".mlp.fc2", c.mlp, D);
  }
  L.ln("backbone.ln_f", D);
  if (c.flow_head) {
    L.linear("flow.action_in", c.action_dim, D);
    L.linear("flow.time", c.time_dim, D);
    L.add("flow.pos", {c.horizon, D});
    head_layout(L, "flow", c);
  }
  if (c.l1_head) {
    L.add("l1.queries", {c.horizon, D});
    head_layout(L, "l1", c);
  }
  if (c.waypoint_head) L.linear("waypoint", D, 3);
  return L.out;
}

}  // namespace qualm::model
