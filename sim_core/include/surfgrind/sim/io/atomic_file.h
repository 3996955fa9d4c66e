// Files written atomically: the bytes go to a temporary file beside the target, which is renamed
// into place only when complete, so a reader never sees a half-written artefact.
#pragma once

#include <cstdio>
#include <filesystem>
#include <string_view>

namespace surfgrind::sim {

class AtomicFile {
 public:
  // Opens `path`.tmp.<pid> for writing. Throws surfgrind::Error naming `path` on failure.
  explicit AtomicFile(std::filesystem::path path);
  ~AtomicFile();  // removes the temporary file unless Commit() succeeded
  AtomicFile(const AtomicFile&) = delete;
  AtomicFile& operator=(const AtomicFile&) = delete;

  FILE* file() { return file_; }
  void Write(const void* data, size_t bytes);  // throws on a short write
  void Write(std::string_view text) { Write(text.data(), text.size()); }
  // Flushes, closes and renames onto the target. Throws surfgrind::Error on failure.
  void Commit();

 private:
  std::filesystem::path path_, tmp_;
  FILE* file_ = nullptr;
  bool committed_ = false;
};

}  // namespace surfgrind::sim
