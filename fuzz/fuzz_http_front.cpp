// Fuzz target: the dashboard front's checks of a request's header values
// (services/dashboard/front.hpp), the first code a hostile client's bytes reach. The input
// is a Host header value and a request target, split at the first newline: the Host is
// reduced to a host name and matched against the names a wildcard-bound dashboard accepts,
// the target's percent-encoding is checked. Besides not crashing, a host name is lowercase
// and holds no port, and in an accepted target every '%' starts a two-digit hex escape.
#include "services/dashboard/front.hpp"

#include <cstddef>
#include <cstdint>
#include <cstdlib>
#include <string>
#include <string_view>

extern "C" int LLVMFuzzerTestOneInput(const std::uint8_t* data, std::size_t size) {
  const std::string_view input(reinterpret_cast<const char*>(data), size);
  const auto newline = input.find('\n');
  const std::string_view host = input.substr(0, newline);
  const std::string_view target =
      newline == std::string_view::npos ? std::string_view() : input.substr(newline + 1);

  const std::string name = qualm::dashboard::host_name(host);
  for (const char c : name) {
    if (c >= 'A' && c <= 'Z') std::abort();  // names are compared lowercased
  }
  // An IPv6 literal keeps its colons, but a name or IPv4 address never has a port left on it.
  if (!name.empty() && name.find(':') != std::string::npos && host.find('[') == std::string::npos)
    std::abort();
  static const auto accepted = qualm::dashboard::accepted_host_names("0.0.0.0", {"robots.example"});
  (void)accepted.count(name);

  if (qualm::dashboard::valid_percent_encoding(target)) {
    const auto hex = [](char c) {
      return (c >= '0' && c <= '9') || (c >= 'a' && c <= 'f') || (c >= 'A' && c <= 'F');
    };
    for (std::size_t i = 0; i < target.size(); ++i) {
      if (target[i] != '%') continue;
      if (i + 2 >= target.size() || !hex(target[i + 1]) || !hex(target[i + 2])) std::abort();
      i += 2;
    }
  }
  return 0;
}
