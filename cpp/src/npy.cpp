// Minimal, strict .npy (format 1.0-3.0) reader for float32 C-order matrices.
#include "aopredict/npy.hpp"

#include <cstdint>
#include <cstring>
#include <fstream>
#include <iterator>
#include <limits>
#include <regex>

namespace aopredict {

namespace {

[[noreturn]] void bad(const std::string& path, const std::string& why) {
  throw NpyError(path + ": " + why);
}

// Value of 'key' in the header dict, up to the next comma at depth 0.
std::string field(const std::string& header, const std::string& key, const std::string& path) {
  const std::string k = "'" + key + "':";
  const auto at = header.find(k);
  if (at == std::string::npos) bad(path, "header has no '" + key + "'");
  std::size_t i = at + k.size(), depth = 0;
  std::string out;
  for (; i < header.size(); ++i) {
    const char c = header[i];
    if (c == '(') ++depth;
    if (c == ')') --depth;
    if (c == ',' && depth == 0) break;
    if (c == '}' && depth == 0) break;
    out += c;
  }
  const auto b = out.find_first_not_of(' '), e = out.find_last_not_of(' ');
  return b == std::string::npos ? "" : out.substr(b, e - b + 1);
}

}  // namespace

NpyMatrix read_npy_matrix(const std::string& path) {
  std::ifstream f(path, std::ios::binary);
  if (!f) bad(path, "cannot open");
  const std::string bytes((std::istreambuf_iterator<char>(f)), std::istreambuf_iterator<char>());
  if (bytes.size() < 10 || bytes.compare(0, 6, "\x93NUMPY") != 0) bad(path, "not a .npy file");
  const int major = static_cast<unsigned char>(bytes[6]);
  std::size_t hlen = 0, start = 0;
  if (major == 1) {
    hlen = std::size_t(static_cast<unsigned char>(bytes[8])) | std::size_t(static_cast<unsigned char>(bytes[9])) << 8;
    start = 10;
  } else if (major == 2 || major == 3) {
    if (bytes.size() < 12) bad(path, "truncated header");
    for (int i = 0; i < 4; ++i) hlen |= std::size_t(static_cast<unsigned char>(bytes[8 + i])) << (8 * i);
    start = 12;
  } else {
    bad(path, "unsupported .npy version " + std::to_string(major));
  }
  if (start + hlen > bytes.size()) bad(path, "truncated header");
  const std::string header = bytes.substr(start, hlen);
  const std::string descr = field(header, "descr", path);
  if (descr != "'<f4'") bad(path, "dtype " + descr + " is not little-endian float32 ('<f4')");
  if (field(header, "fortran_order", path) != "False") bad(path, "not in C order");
  const std::string shape = field(header, "shape", path);
  static const std::regex one(R"(\(\s*(\d+)\s*,\s*\))"), two(R"(\(\s*(\d+)\s*,\s*(\d+)\s*,?\s*\))");
  std::smatch m;
  NpyMatrix out;
  const auto dim = [&](const std::string& v) {
    if (v.size() > 9) bad(path, "bad shape " + shape);  // > 1e9: never a matrix we take
    return std::stol(v);
  };
  if (std::regex_match(shape, m, two)) {
    out.rows = dim(m[1]), out.cols = dim(m[2]);
  } else if (std::regex_match(shape, m, one)) {
    out.rows = 1, out.cols = dim(m[1]);
  } else {
    bad(path, "shape " + shape + " is not 1-D or 2-D");
  }
  if (out.rows <= 0 || out.cols <= 0 || out.rows > (1L << 26) / out.cols) bad(path, "bad shape " + shape);
  const std::size_t count = std::size_t(out.rows) * std::size_t(out.cols);
  const std::size_t have = bytes.size() - start - hlen;
  if (have != count * sizeof(float))
    bad(path, "data is " + std::to_string(have) + " bytes, shape " + shape + " needs " +
                  std::to_string(count * sizeof(float)));
  out.data.resize(count);
  std::memcpy(out.data.data(), bytes.data() + start + hlen, have);
  return out;
}

}  // namespace aopredict
