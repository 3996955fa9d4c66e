#include "surfgrind/sim/io/atomic_file.h"

#include <unistd.h>

#include <cerrno>
#include <cstring>
#include <string>

#include "surfgrind/sim/error.h"

namespace surfgrind::sim {

AtomicFile::AtomicFile(std::filesystem::path path) : path_(std::move(path)) {
  tmp_ = path_;
  tmp_ += ".tmp." + std::to_string(::getpid());
  file_ = std::fopen(tmp_.c_str(), "wb");
  if (file_ == nullptr) {
    throw Error(ErrorCode::kInvalidArgument, path_.string(),
                std::string("cannot be written: ") + std::strerror(errno));
  }
}

AtomicFile::~AtomicFile() {
  if (file_ != nullptr) std::fclose(file_);
  if (!committed_) {
    std::error_code ignored;
    std::filesystem::remove(tmp_, ignored);
  }
}

void AtomicFile::Write(const void* data, size_t bytes) {
  if (bytes != 0 && std::fwrite(data, 1, bytes, file_) != bytes) {
    throw Error(ErrorCode::kInvalidArgument, path_.string(),
                std::string("write failed: ") + std::strerror(errno));
  }
}

void AtomicFile::Commit() {
  const bool ok = std::fflush(file_) == 0 && ::fsync(::fileno(file_)) == 0;
  const int err = errno;
  const bool closed = std::fclose(file_) == 0;
  file_ = nullptr;
  if (!ok || !closed) {
    throw Error(ErrorCode::kInvalidArgument, path_.string(),
                std::string("write failed: ") + std::strerror(err));
  }
  std::error_code ec;
  std::filesystem::rename(tmp_, path_, ec);
  if (ec) {
    throw Error(ErrorCode::kInvalidArgument, path_.string(),
                "cannot be renamed into place: " + ec.message());
  }
  committed_ = true;
}

}  // namespace surfgrind::sim
