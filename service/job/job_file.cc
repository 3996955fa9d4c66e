#include <fcntl.h>
#include <google/protobuf/util/json_util.h>
#include <sys/stat.h>
#include <unistd.h>

#include <cctype>
#include <cerrno>
#include <cstring>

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
  // Only a file that does not exist is NOT_FOUND; one that exists but cannot be read (a folder,
  // no permission) is INVALID_ARGUMENT with the system's reason.
  const std::string name = path.string();
  const auto fail = [&](int err) {
    if (err == ENOENT || err == ENOTDIR) throw Error(ErrorCode::kNotFound, name, "no such file");
    if (err == EISDIR) ThrowInvalid(name, "is a directory, not a job file");
    ThrowInvalid(name, std::string("cannot be read: ") + std::strerror(err));
  };
  if (name.empty()) ThrowInvalid("job file", "empty path");
  const int fd = ::open(name.c_str(), O_RDONLY | O_CLOEXEC);
  if (fd < 0) fail(errno);
  std::string text;
  int err = 0;
  struct stat st {};
  if (::fstat(fd, &st) != 0) {
    err = errno;
  } else if (S_ISDIR(st.st_mode)) {
    err = EISDIR;
  } else {
    char buf[1 << 16];
    for (;;) {
      const ssize_t n = ::read(fd, buf, sizeof buf);
      if (n > 0) {
        text.append(buf, static_cast<size_t>(n));
      } else if (n == 0) {
        break;
      } else if (errno != EINTR) {
        err = errno;
        break;
      }
    }
  }
  ::close(fd);
  if (err != 0) fail(err);
  JobFile f;
  f.path = path;
  std::error_code ec;
  f.base_dir = std::filesystem::absolute(path, ec).parent_path();
  f.job = ParseJobJson(text, name);
  return f;
}

}  // namespace surfgrind::service
