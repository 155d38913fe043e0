// One writer for what Qualm's commands print: rows under named columns, as an aligned text
// table for people, as CSV (RFC 4180) for spreadsheets, or as JSON (an array of objects)
// for programs. Cells are JSON values, so JSON output keeps numbers numbers.
//
//   base::write_rows(std::cout, {"robot", "episodes"}, rows, base::Format::csv);
//
// Thread-safety: pure functions over their arguments.
#pragma once

#include <nlohmann/json.hpp>

#include <iosfwd>
#include <string>
#include <string_view>
#include <vector>

namespace qualm::base {

enum class Format { table, csv, json };

/// "table" | "csv" | "json"; throws std::invalid_argument otherwise.
Format parse_format(const std::string& name);

/// One CSV field, RFC 4180: quoted when it holds a comma, a double quote, CR or LF, with
/// inner quotes doubled.
std::string csv_field(std::string_view text);

/// One CSV record (fields joined by commas, CRLF-free: a "\n" ends it).
void write_csv_record(std::ostream& out, const std::vector<std::string>& fields);

/// A cell as text: null as "", strings as they are, floats with 6 significant digits
/// (fixed notation from 1e-4 to 1e6, so one column does not mix 9.09e-4 and 0.0050 when
/// both are in range), integers and booleans as JSON prints them.
std::string cell_text(const nlohmann::json& cell);

/// `rows` is an array of arrays, each as long as `columns`. The text table shows floats as
/// cell_text does and cuts cells longer than 48 characters; CSV and JSON never cut and keep
/// every digit.
void write_rows(std::ostream& out, const std::vector<std::string>& columns,
                const nlohmann::json& rows, Format format);

/// Objects (one per row) printed under `columns`: a missing key is an empty cell.
void write_objects(std::ostream& out, const std::vector<std::string>& columns,
                   const nlohmann::json& objects, Format format);

}  // namespace qualm::base
