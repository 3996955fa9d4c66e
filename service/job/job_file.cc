#include <google/protobuf/util/json_util.h>

#include <cctype>
#include <fstream>
#include <sstream>

#include "surfgrind/service/job.h"
#include "surfgrind/sim/error.h"

namespace surfgrind::service {
namespace {

// protobuf names fields in its messages by their proto names (degree_u); users write the JSON
// names (degreeU). Rewrite the identifiers inside the "(path)" prefix to the JSON spelling.
std::string ToJsonFieldNames(std::string msg) {
  const size_t open = msg.find('('), close = msg.find(')');
  if (open != 0 || close == std::string::npos) return msg;
  std::string out;
  for (size_t i = 0; i < msg.size(); ++i) {
    if (i > open && i < close && msg[i] == '_' && i + 1 < close &&
        std::islower(static_cast<unsigned char>(msg[i + 1]))) {
      out += static_cast<char>(std::toupper(static_cast<unsigned char>(msg[++i])));
    } else {
      out += msg[i];
    }
  }
  return out;
}

std::string OneLine(std::string s) {
  for (char& c : s) {
    if (c == '\n' || c == '\r') c = ' ';
  }
  while (!s.empty() && (s.back() == ' ' || s.back() == '^')) s.pop_back();
  return s;
}

}  // namespace

v1::Job ParseJobJson(std::string_view json, const std::string& source) {
  v1::Job job;
  google::protobuf::util::JsonParseOptions options;
  options.ignore_unknown_fields = false;  // a misspelt field is an error, never ignored
  const auto status = google::protobuf::util::JsonStringToMessage(
      google::protobuf::StringPiece(json.data(), json.size()), &job, options);
  if (!status.ok()) {
    ThrowInvalid(source,
                 "is not a valid job: " + ToJsonFieldNames(OneLine(std::string(status.message()))));
  }
  return job;
}

JobFile LoadJobFile(const std::filesystem::path& path) {
  std::ifstream in(path, std::ios::binary);
  std::error_code ec;
  if (!in || std::filesystem::is_directory(path, ec)) {
    throw Error(ErrorCode::kNotFound, path.string(), "cannot be read (no such file?)");
  }
  std::ostringstream text;
  text << in.rdbuf();
  JobFile f;
  f.path = path;
  f.base_dir = std::filesystem::absolute(path, ec).parent_path();
  f.job = ParseJobJson(text.str(), path.string());
  return f;
}

}  // namespace surfgrind::service
