#include "files.h"

#include <fcntl.h>
#include <sys/file.h>
#include <sys/stat.h>
#include <unistd.h>

#include <cerrno>
#include <cstring>
#include <random>
#include <utility>

#include "surfgrind/sim/error.h"

namespace surfgrind::store::internal {
namespace {

constexpr std::string_view kTmpInfix = ".tmp.";

[[noreturn]] void ThrowErrno(const std::filesystem::path& path, std::string_view what, int err) {
  const ErrorCode code = err == ENOSPC || err == EDQUOT || err == EFBIG
                             ? ErrorCode::kResourceExhausted
                             : ErrorCode::kInternal;
  throw Error(code, path.string(), std::string(what) + ": " + std::strerror(err));
}

// Closes a descriptor on scope exit unless released.
class Fd {
 public:
  explicit Fd(int fd) : fd_(fd) {}
  ~Fd() {
    if (fd_ >= 0) ::close(fd_);
  }
  Fd(const Fd&) = delete;
  Fd& operator=(const Fd&) = delete;
  int get() const { return fd_; }
  int Release() { return std::exchange(fd_, -1); }

 private:
  int fd_;
};

void FsyncDir(const std::filesystem::path& dir) {
  Fd fd(::open(dir.c_str(), O_RDONLY | O_DIRECTORY | O_CLOEXEC));
  if (fd.get() < 0) ThrowErrno(dir, "cannot be opened to sync", errno);
  if (::fsync(fd.get()) != 0) ThrowErrno(dir, "cannot be synced", errno);
}

void WriteAll(int fd, std::string_view bytes, const std::filesystem::path& path) {
  while (!bytes.empty()) {
    const ssize_t n = ::write(fd, bytes.data(), bytes.size());
    if (n < 0) {
      if (errno == EINTR) continue;
      ThrowErrno(path, "write failed", errno);
    }
    bytes.remove_prefix(static_cast<size_t>(n));
  }
}

}  // namespace

std::string RandomHex(int bytes) {
  static constexpr char kHex[] = "0123456789abcdef";
  std::random_device rd;
  std::string out;
  out.reserve(2 * bytes);
  unsigned int word = 0;
  for (int i = 0; i < bytes; ++i) {
    if (i % 4 == 0) word = rd();  // random_device yields 32 bits per call
    const unsigned int byte = (word >> (8 * (i % 4))) & 0xffu;
    out += kHex[byte >> 4];
    out += kHex[byte & 0xfu];
  }
  return out;
}

std::string TemporaryName(std::string_view name) {
  // Appended piece by piece: GCC 12's -Wrestrict misfires on `"." + std::string(...)` at -O3.
  std::string out;
  out.reserve(1 + name.size() + kTmpInfix.size() + 16);
  out.push_back('.');
  out.append(name).append(kTmpInfix).append(RandomHex(8));
  return out;
}

bool IsTemporaryName(std::string_view name) {
  return name.size() > 1 && name[0] == '.' && name.find(kTmpInfix) != std::string_view::npos;
}

void WriteFileDurably(const std::filesystem::path& path, std::string_view bytes) {
  const std::filesystem::path tmp = path.parent_path() / TemporaryName(path.filename().string());
  // O_EXCL: the random name is ours alone, so two writers of one artefact never share a file.
  Fd fd(::open(tmp.c_str(), O_WRONLY | O_CREAT | O_EXCL | O_CLOEXEC, 0644));
  if (fd.get() < 0) ThrowErrno(path, "cannot be written", errno);
  try {
    WriteAll(fd.get(), bytes, path);
    if (::fsync(fd.get()) != 0) ThrowErrno(path, "cannot be synced", errno);
    if (::close(fd.Release()) != 0) ThrowErrno(path, "write failed on close", errno);
    if (::rename(tmp.c_str(), path.c_str()) != 0) {
      ThrowErrno(path, "cannot be renamed into place", errno);
    }
  } catch (...) {
    ::unlink(tmp.c_str());
    throw;
  }
  // The rename is durable only once the folder's entry is.
  FsyncDir(path.parent_path());
}

void WriteFilesDurably(const std::filesystem::path& dir,
                       const std::vector<std::pair<std::string, std::string_view>>& files) {
  if (::mkdir(dir.c_str(), 0755) != 0 && errno != EEXIST) {
    ThrowErrno(dir, "cannot be created", errno);
  }
  std::vector<std::filesystem::path> temporaries;
  try {
    for (const auto& [name, bytes] : files) {
      const std::filesystem::path path = dir / name;
      temporaries.push_back(dir / TemporaryName(name));
      Fd fd(::open(temporaries.back().c_str(), O_WRONLY | O_CREAT | O_EXCL | O_CLOEXEC, 0644));
      if (fd.get() < 0) ThrowErrno(path, "cannot be written", errno);
      WriteAll(fd.get(), bytes, path);
      if (::close(fd.Release()) != 0) ThrowErrno(path, "write failed on close", errno);
    }
    for (size_t k = 0; k < files.size(); ++k) {
      const std::filesystem::path path = dir / files[k].first;
      if (::rename(temporaries[k].c_str(), path.c_str()) != 0) {
        ThrowErrno(path, "cannot be renamed into place", errno);
      }
    }
  } catch (...) {
    for (const auto& t : temporaries) ::unlink(t.c_str());
    throw;
  }
  Fd fd(::open(dir.c_str(), O_RDONLY | O_DIRECTORY | O_CLOEXEC));
  if (fd.get() < 0) ThrowErrno(dir, "cannot be opened to sync", errno);
  if (::syncfs(fd.get()) != 0) ThrowErrno(dir, "cannot be synced", errno);
}

void WriteFileAtDurably(const std::filesystem::path& path, uint64_t offset,
                        std::string_view bytes) {
  struct stat st {};
  const bool existed = ::stat(path.c_str(), &st) == 0;
  Fd fd(::open(path.c_str(), O_WRONLY | O_CREAT | O_CLOEXEC, 0644));
  if (fd.get() < 0) ThrowErrno(path, "cannot be written", errno);
  if (::fstat(fd.get(), &st) != 0) ThrowErrno(path, "cannot be examined", errno);
  if (static_cast<uint64_t>(st.st_size) < offset) {
    throw Error(ErrorCode::kFailedPrecondition, path.string(),
                "holds " + std::to_string(st.st_size) + " bytes, fewer than the " +
                    std::to_string(offset) + " already recorded");
  }
  uint64_t at = offset;
  while (!bytes.empty()) {
    const ssize_t n = ::pwrite(fd.get(), bytes.data(), bytes.size(), static_cast<off_t>(at));
    if (n < 0) {
      if (errno == EINTR) continue;
      ThrowErrno(path, "write failed", errno);
    }
    bytes.remove_prefix(static_cast<size_t>(n));
    at += static_cast<uint64_t>(n);
  }
  if (::ftruncate(fd.get(), static_cast<off_t>(at)) != 0) {
    ThrowErrno(path, "cannot be cut to its length", errno);
  }
  if (::fdatasync(fd.get()) != 0) ThrowErrno(path, "cannot be synced", errno);
  if (::close(fd.Release()) != 0) ThrowErrno(path, "write failed on close", errno);
  if (!existed) FsyncDir(path.parent_path());
}

void CreateDirectoryDurably(const std::filesystem::path& dir) {
  if (::mkdir(dir.c_str(), 0755) == 0) {
    FsyncDir(dir.parent_path());
  } else if (errno != EEXIST) {
    ThrowErrno(dir, "cannot be created", errno);
  } else if (!std::filesystem::is_directory(dir)) {
    throw Error(ErrorCode::kInternal, dir.string(), "exists but is not a directory");
  }
}

std::optional<std::string> ReadWholeFile(const std::filesystem::path& path) {
  Fd fd(::open(path.c_str(), O_RDONLY | O_CLOEXEC));
  if (fd.get() < 0) {
    if (errno == ENOENT) return std::nullopt;
    ThrowErrno(path, "cannot be read", errno);
  }
  std::string out;
  char buffer[1 << 16];
  for (;;) {
    const ssize_t n = ::read(fd.get(), buffer, sizeof buffer);
    if (n < 0) {
      if (errno == EINTR) continue;
      ThrowErrno(path, "cannot be read", errno);
    }
    if (n == 0) break;
    out.append(buffer, static_cast<size_t>(n));
  }
  return out;
}

DirLock::DirLock(const std::filesystem::path& path) {
  Fd fd(::open(path.c_str(), O_RDWR | O_CREAT | O_CLOEXEC, 0644));
  if (fd.get() < 0) ThrowErrno(path, "cannot be opened", errno);
  if (::flock(fd.get(), LOCK_EX | LOCK_NB) != 0) {
    if (errno != EWOULDBLOCK) ThrowErrno(path, "cannot be locked", errno);
    std::string holder = ReadWholeFile(path).value_or("");
    while (!holder.empty() && (holder.back() == '\n' || holder.back() == ' ')) holder.pop_back();
    throw Error(ErrorCode::kFailedPrecondition, path.string(),
                "is locked: the store is open in another process or Store" +
                    (holder.empty() ? std::string() : " (pid " + holder + ")"));
  }
  // Best effort: the pid only improves the message above; the lock is what protects.
  const std::string pid = std::to_string(::getpid()) + "\n";
  if (::ftruncate(fd.get(), 0) == 0) {
    [[maybe_unused]] const ssize_t n = ::pwrite(fd.get(), pid.data(), pid.size(), 0);
  }
  fd_ = fd.Release();
}

DirLock::~DirLock() {
  if (fd_ >= 0) ::close(fd_);  // closing drops the flock
}

}  // namespace surfgrind::store::internal
