// Fuzz target: the weights file loader (model/weights.hpp, Weights::from_bytes, which
// Weights::load and read_tensor_file run on a file's bytes). The input is a whole
// weights file. Its trailing FNV-1a checksum is recomputed first when the input's last
// byte is even, so the fuzzer also reaches the header, config, vocabulary and tensor
// checks behind it; odd inputs test the checksum itself.
#include "fuzz/fuzz_support.hpp"
#include "model/weights.hpp"

#include <cstring>
#include <stdexcept>

namespace {

// The checksum of model/weights.cpp: FNV-1a over every byte before the last 8.
void fix_checksum(std::string& bytes) {
  std::uint64_t h = 0xcbf29ce484222325ULL;
  for (std::size_t i = 0; i < bytes.size() - 8; ++i) {
    h ^= static_cast<unsigned char>(bytes[i]);
    h *= 0x100000001b3ULL;
  }
  std::memcpy(bytes.data() + bytes.size() - 8, &h, 8);
}

}  // namespace

extern "C" int LLVMFuzzerTestOneInput(const std::uint8_t* data, std::size_t size) {
  std::string bytes(qualm::fuzz::as_text(data, size));
  if (bytes.size() >= 8 && bytes.back() % 2 == 0) fix_checksum(bytes);
  try {
    nlohmann::json meta;
    const auto w = qualm::model::Weights::from_bytes("fuzz.qvla", bytes, &meta);
    // A loaded model must be usable: every tensor the config implies is addressable.
    for (const auto& t : w.tensors) {
      if (w.tensor(t.name) + t.size() > w.data.data() + w.data.size()) __builtin_trap();
    }
    (void)w.with_heads(w.config.flow_head, w.config.l1_head);
  } catch (const std::exception&) {
    // Refused with a message: the loader's documented answer to a bad file.
  }
  return 0;
}
