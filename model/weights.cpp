#include "model/weights.hpp"

#include "model/rng.hpp"

#include <cmath>
#include <cstdio>
#include <cstring>
#include <filesystem>
#include <fstream>
#include <limits>
#include <sstream>
#include <stdexcept>

namespace qualm::model {

namespace {

constexpr char kMagic[8] = {'Q', 'U', 'A', 'L', 'M', 'V', 'L', 'A'};
constexpr std::size_t kPrefix = 20;  // magic + version + header length

std::uint64_t fnv1a(const unsigned char* p, std::size_t n,
                    std::uint64_t h = 0xcbf29ce484222325ULL) {
  for (std::size_t i = 0; i < n; ++i) {
    h ^= p[i];
    h *= 0x100000001b3ULL;
  }
  return h;
}

// A JSON integer as int64. nlohmann's get<std::int64_t>() also takes a float and casts it,
// which is undefined beyond int64's range; a header's sizes and offsets must be integers.
std::int64_t integer(const nlohmann::json& j) {
  if (j.is_number_unsigned() && j.get<std::uint64_t>() > std::uint64_t(INT64_MAX))
    throw std::runtime_error(j.dump() + " is too large");
  if (!j.is_number_integer()) throw std::runtime_error(j.dump() + " is not an integer");
  return j.get<std::int64_t>();
}

std::string shape_str(const std::vector<int>& s) {
  std::string r = "[";
  for (std::size_t i = 0; i < s.size(); ++i) r += (i ? "," : "") + std::to_string(s[i]);
  return r + "]";
}

bool ends_with(const std::string& s, const std::string& suffix) {
  return s.size() >= suffix.size() &&
         s.compare(s.size() - suffix.size(), suffix.size(), suffix) == 0;
}

}  // namespace

// ---- generic tensor file -----------------------------------------------------------------
void write_tensor_file(const std::string& path, nlohmann::json header,
                       const std::vector<TensorInfo>& tensors, const float* data) {
  auto& list = header["tensors"] = nlohmann::json::array();
  std::int64_t total = 0;
  for (const auto& t : tensors) {
    list.push_back({{"name", t.name}, {"shape", t.shape}, {"offset", t.offset * 4}});
    total = std::max(total, t.offset + t.size());
  }
  header["data_bytes"] = total * 4;
  const std::string js = header.dump();

  std::string buf;
  buf.reserve(kPrefix + js.size() + total * 4 + 8);
  buf.append(kMagic, 8);
  const std::uint32_t version = kWeightsVersion;
  const std::uint64_t jlen = js.size();
  buf.append(reinterpret_cast<const char*>(&version), 4);
  buf.append(reinterpret_cast<const char*>(&jlen), 8);
  buf.append(js);
  buf.append(reinterpret_cast<const char*>(data), total * 4);
  const std::uint64_t sum = fnv1a(reinterpret_cast<const unsigned char*>(buf.data()), buf.size());
  buf.append(reinterpret_cast<const char*>(&sum), 8);

  const std::string tmp = path + ".tmp";
  {
    std::ofstream f(tmp, std::ios::binary | std::ios::trunc);
    if (!f) throw std::runtime_error("cannot write '" + tmp + "'");
    f.write(buf.data(), static_cast<std::streamsize>(buf.size()));
    if (!f) throw std::runtime_error("write failed for '" + tmp + "'");
  }
  std::filesystem::rename(tmp, path);
}

namespace {

std::string read_file_bytes(const std::string& path) {
  std::ifstream f(path, std::ios::binary);
  if (!f) throw std::runtime_error("weights file '" + path + "': cannot open");
  return std::string((std::istreambuf_iterator<char>(f)), std::istreambuf_iterator<char>());
}

}  // namespace

nlohmann::json read_tensor_file(const std::string& path, AlignedVector<float>& data) {
  return parse_tensor_file(path, read_file_bytes(path), data);
}

nlohmann::json parse_tensor_file(const std::string& path, std::string_view buf,
                                 AlignedVector<float>& data) {
  auto fail = [&](const std::string& what) -> std::runtime_error {
    return std::runtime_error("weights file '" + path + "': " + what);
  };
  const std::size_t size = buf.size();
  if (size < kPrefix + 8)
    throw fail("truncated: " + std::to_string(size) + " bytes, too short for a header");
  if (std::memcmp(buf.data(), kMagic, 8) != 0)
    throw fail("bad magic at byte offset 0 (not a Qualm weights file)");
  std::uint32_t version;
  std::uint64_t jlen;
  std::memcpy(&version, buf.data() + 8, 4);
  std::memcpy(&jlen, buf.data() + 12, 8);
  if (version != kWeightsVersion)
    throw fail("unsupported version " + std::to_string(version) + " at byte offset 8 (expected " +
               std::to_string(kWeightsVersion) + ")");
  if (jlen > size - kPrefix - 8)
    throw fail("truncated: header length " + std::to_string(jlen) +
               " at byte offset 12 exceeds the file (" + std::to_string(size) + " bytes)");
  nlohmann::json header;
  try {
    header = nlohmann::json::parse(buf.begin() + kPrefix, buf.begin() + kPrefix + jlen);
  } catch (const std::exception& e) {
    throw fail("corrupt JSON header at byte offset " + std::to_string(kPrefix) + ": " + e.what());
  }
  const std::size_t data_start = kPrefix + jlen;
  std::int64_t data_bytes = 0;
  try {
    data_bytes = integer(header.at("data_bytes"));
    if (!header.at("tensors").is_array()) throw std::runtime_error("'tensors' is not an array");
  } catch (const std::exception& e) {
    throw fail(std::string("header: ") + e.what());
  }
  if (data_bytes < 0 || data_bytes % 4 != 0)
    throw fail("header: bad data_bytes " + std::to_string(data_bytes));
  const std::size_t expected = data_start + std::size_t(data_bytes) + 8;
  if (size < expected)
    throw fail("truncated: " + std::to_string(size) + " bytes, header promises " +
               std::to_string(expected) + " (data ends at byte offset " +
               std::to_string(data_start + data_bytes) + ")");
  if (size > expected)
    throw fail(std::to_string(size - expected) + " unexpected trailing bytes after byte offset " +
               std::to_string(expected));
  const std::int64_t data_floats = data_bytes / 4;
  for (const auto& t : header["tensors"]) {
    std::string name;
    std::int64_t off = 0, n = 1;
    try {
      name = t.at("name").get<std::string>();
      off = integer(t.at("offset"));
      for (const auto& dim : t.at("shape")) {
        const std::int64_t s = integer(dim);
        if (s < 0 || s > std::numeric_limits<int>::max())
          throw std::runtime_error("dimension " + std::to_string(s) + " out of range");
        // A product beyond the data section is refused below; stop before it can overflow.
        n = s == 0 || n <= data_floats / s ? n * s : data_floats + 1;
      }
    } catch (const std::exception& e) {
      throw fail("header: malformed tensor entry '" + name + "': " + e.what());
    }
    if (off < 0 || off % 4 != 0 || n > data_floats || off > data_bytes - n * 4)
      throw fail("tensor '" + name + "' at data byte offset " + std::to_string(off) + " (" +
                 std::to_string(n * 4) + " bytes) is outside the data section (" +
                 std::to_string(data_bytes) + " bytes)");
  }
  std::uint64_t stored;
  std::memcpy(&stored, buf.data() + size - 8, 8);
  const std::uint64_t sum = fnv1a(reinterpret_cast<const unsigned char*>(buf.data()), size - 8);
  if (stored != sum)
    throw fail("checksum mismatch (stored at byte offset " + std::to_string(size - 8) +
               "): the file is corrupt");
  data.resize(std::size_t(data_bytes / 4));
  std::memcpy(data.data(), buf.data() + data_start, std::size_t(data_bytes));
  return header;
}

// ---- Weights -----------------------------------------------------------------------------
Weights Weights::init(const ModelConfig& config, const Vocabulary& vocab, std::uint64_t seed) {
  Weights w;
  w.config = config;
  w.vocab = vocab;
  w.tensors = parameter_layout(config, vocab.size());
  const auto& last = w.tensors.back();
  w.data.assign(std::size_t(last.offset + last.size()), 0.0f);
  Rng rng(seed);
  const double resid = 0.02 / std::sqrt(2.0 * (config.layers + config.head_layers));
  for (const auto& t : w.tensors) {
    float* p = w.data.data() + t.offset;
    if (ends_with(t.name, ".g")) {  // LayerNorm gain
      std::fill(p, p + t.size(), 1.0f);
    } else if (t.shape.size() >= 2) {  // matrices, embeddings, positions
      double std = 0.02;
      if (ends_with(t.name, "proj.w") || ends_with(t.name, "fc2.w")) std = resid;
      if (ends_with(t.name, ".out.w")) std = 0.002;  // heads start near zero output
      // The stem's convolutions feed GELU and a softmax, not a residual stream: He
      // initialisation, so its feature maps (and the softmax's peaks) start at unit scale.
      if (t.name.rfind("stem.conv", 0) == 0) std = std::sqrt(2.0 / t.shape[0]);
      for (std::int64_t i = 0; i < t.size(); ++i) p[i] = float(std * rng.normal());
    }  // biases and LayerNorm offsets stay 0
  }
  return w;
}

const TensorInfo& Weights::info(const std::string& name) const {
  for (const auto& t : tensors)
    if (t.name == name) return t;
  throw std::out_of_range("no tensor named '" + name + "'");
}
const float* Weights::tensor(const std::string& name) const {
  return data.data() + info(name).offset;
}
float* Weights::tensor(const std::string& name) { return data.data() + info(name).offset; }

Weights Weights::with_heads(bool flow, bool l1) const {
  if ((flow && !config.flow_head) || (l1 && !config.l1_head))
    throw std::invalid_argument("with_heads: the weights lack a requested head");
  Weights w;
  w.config = config;
  w.config.flow_head = flow;
  w.config.l1_head = l1;
  w.vocab = vocab;
  w.tensors = parameter_layout(w.config, vocab.size());
  const auto& last = w.tensors.back();
  w.data.resize(std::size_t(last.offset + last.size()));
  for (const auto& t : w.tensors) {
    const float* src = tensor(t.name);
    std::copy(src, src + t.size(), w.data.data() + t.offset);
  }
  return w;
}

void Weights::save(const std::string& path, const nlohmann::json& meta) const {
  nlohmann::json h;
  h["kind"] = "qualm-vla-weights";
  h["config"] = config;
  h["vocab"] = vocab.words();
  if (!meta.is_null()) h["meta"] = meta;
  write_tensor_file(path, h, tensors, data.data());
}

Weights Weights::load(const std::string& path, nlohmann::json* meta) {
  return from_bytes(path, read_file_bytes(path), meta);
}

Weights Weights::from_bytes(const std::string& path, std::string_view bytes, nlohmann::json* meta) {
  auto fail = [&](const std::string& what) -> std::runtime_error {
    return std::runtime_error("weights file '" + path + "': " + what);
  };
  Weights w;
  nlohmann::json h = parse_tensor_file(path, bytes, w.data);
  try {
    if (h.at("kind").get<std::string>() != "qualm-vla-weights")
      throw std::runtime_error("kind is '" + h.at("kind").get<std::string>() +
                               "', not qualm-vla-weights");
    w.config = h.at("config").get<ModelConfig>();
    w.config.validate();
    w.vocab = Vocabulary::from_words(h.at("vocab").get<std::vector<std::string>>());
  } catch (const std::exception& e) {
    throw fail(std::string("header: ") + e.what());
  }
  w.tensors = parameter_layout(w.config, w.vocab.size());
  const auto& file_tensors = h["tensors"];
  if (file_tensors.size() != w.tensors.size())
    throw fail("has " + std::to_string(file_tensors.size()) + " tensors, the config implies " +
               std::to_string(w.tensors.size()));
  for (std::size_t i = 0; i < w.tensors.size(); ++i) {
    const auto& want = w.tensors[i];
    const auto& got = file_tensors[i];
    const auto name = got.at("name").get<std::string>();
    const auto shape = got.at("shape").get<std::vector<int>>();
    const auto off = got.at("offset").get<std::int64_t>();
    if (name != want.name)
      throw fail("tensor #" + std::to_string(i) + " is '" + name + "', expected '" + want.name +
                 "'");
    if (shape != want.shape)
      throw fail("tensor '" + name + "' has shape " + shape_str(shape) + ", the config implies " +
                 shape_str(want.shape));
    if (off != want.offset * 4)
      throw fail("tensor '" + name + "' at data byte offset " + std::to_string(off) +
                 ", expected " + std::to_string(want.offset * 4));
  }
  const auto& last = w.tensors.back();
  if (std::int64_t(w.data.size()) != last.offset + last.size())
    throw fail("data section holds " + std::to_string(w.data.size()) +
               " floats, the config implies " + std::to_string(last.offset + last.size()));
  for (std::size_t i = 0; i < w.data.size(); ++i)
    if (!std::isfinite(w.data[i])) {
      for (const auto& t : w.tensors)
        if (std::int64_t(i) >= t.offset && std::int64_t(i) < t.offset + t.size())
          throw fail("tensor '" + t.name + "' holds a non-finite value at element " +
                     std::to_string(i - t.offset));
    }
  if (meta) *meta = h.value("meta", nlohmann::json::object());
  return w;
}

}  // namespace qualm::model
