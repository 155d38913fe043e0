#include "base/table.hpp"

#include <algorithm>
#include <cmath>
#include <cstdio>
#include <ostream>
#include <stdexcept>

namespace qualm::base {

Format parse_format(const std::string& name) {
  if (name == "table") return Format::table;
  if (name == "csv") return Format::csv;
  if (name == "json") return Format::json;
  throw std::invalid_argument("unknown format '" + name + "' (table, csv or json)");
}

std::string csv_field(std::string_view text) {
  if (text.find_first_of(",\"\r\n") == std::string_view::npos) return std::string(text);
  std::string out = "\"";
  for (char c : text) {
    if (c == '"') out += '"';
    out += c;
  }
  return out + "\"";
}

void write_csv_record(std::ostream& out, const std::vector<std::string>& fields) {
  for (std::size_t i = 0; i < fields.size(); ++i) out << (i ? "," : "") << csv_field(fields[i]);
  out << "\n";
}

std::string cell_text(const nlohmann::json& cell) {
  if (cell.is_null()) return "";
  if (cell.is_string()) return cell.get<std::string>();
  if (cell.is_number_float()) {
    const double v = cell.get<double>();
    const double a = std::fabs(v);
    char buf[40];
    if (a == 0 || (a >= 1e-4 && a < 1e6))
      std::snprintf(buf, sizeof buf, "%.*f",
                    std::max(0, 5 - int(std::floor(std::log10(a ? a : 1)))), v);
    else
      std::snprintf(buf, sizeof buf, "%.5e", v);
    // 0.500000 -> 0.5: trailing zeros say nothing.
    std::string s = buf;
    if (s.find('.') != std::string::npos && s.find('e') == std::string::npos) {
      while (s.back() == '0') s.pop_back();
      if (s.back() == '.') s.pop_back();
    }
    return s;
  }
  return cell.dump();
}

namespace {

void write_table(std::ostream& out, const std::vector<std::string>& columns,
                 const nlohmann::json& rows) {
  constexpr std::size_t kMaxWidth = 48;
  auto clip = [&](std::string v) {
    if (v.size() > kMaxWidth) v = v.substr(0, kMaxWidth - 3) + "...";
    return v;
  };
  std::vector<std::size_t> width(columns.size());
  for (std::size_t c = 0; c < columns.size(); ++c) width[c] = columns[c].size();
  for (const auto& row : rows)
    for (std::size_t c = 0; c < columns.size() && c < row.size(); ++c)
      width[c] = std::max(width[c], clip(cell_text(row[c])).size());
  auto line = [&](auto get) {
    std::string s;
    for (std::size_t c = 0; c < columns.size(); ++c) {
      const std::string v = clip(get(c));
      s += v + std::string(width[c] - std::min(width[c], v.size()) + 2, ' ');
    }
    while (!s.empty() && s.back() == ' ') s.pop_back();
    out << s << "\n";
  };
  line([&](std::size_t c) { return columns[c]; });
  for (const auto& row : rows)
    line([&](std::size_t c) { return c < row.size() ? cell_text(row[c]) : std::string(); });
}

}  // namespace

void write_rows(std::ostream& out, const std::vector<std::string>& columns,
                const nlohmann::json& rows, Format format) {
  switch (format) {
    case Format::json: {
      nlohmann::json objects = nlohmann::json::array();
      for (const auto& row : rows) {
        nlohmann::json o = nlohmann::json::object();
        for (std::size_t c = 0; c < columns.size(); ++c)
          o[columns[c]] = c < row.size() ? row[c] : nlohmann::json();
        objects.push_back(std::move(o));
      }
      out << objects.dump(2) << "\n";
      return;
    }
    case Format::csv: {
      write_csv_record(out, columns);
      std::vector<std::string> fields;
      for (const auto& row : rows) {
        fields.clear();
        // Full precision: a CSV is read by programs, not by eye.
        for (std::size_t c = 0; c < columns.size(); ++c)
          fields.push_back(c >= row.size()            ? std::string()
                           : row[c].is_number_float() ? row[c].dump()
                                                      : cell_text(row[c]));
        write_csv_record(out, fields);
      }
      return;
    }
    case Format::table:
      write_table(out, columns, rows);
      return;
  }
}

void write_objects(std::ostream& out, const std::vector<std::string>& columns,
                   const nlohmann::json& objects, Format format) {
  nlohmann::json rows = nlohmann::json::array();
  for (const auto& o : objects) {
    nlohmann::json row = nlohmann::json::array();
    for (const auto& c : columns) row.push_back(o.contains(c) ? o[c] : nlohmann::json());
    rows.push_back(std::move(row));
  }
  write_rows(out, columns, rows, format);
}

}  // namespace qualm::base
