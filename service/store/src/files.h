// Durable file operations for the store's artefacts and its lock, on POSIX calls so that every
// fsync the guarantees rest on is explicit.
#pragma once

#include <cstdint>
#include <filesystem>
#include <optional>
#include <string>
#include <string_view>
#include <utility>
#include <vector>

namespace surfgrind::store::internal {

// Hex digits from std::random_device (2 per byte).
std::string RandomHex(int bytes);

// Temporaries are "." + name + ".tmp." + random hex, in the target's folder; artefact names never
// start with '.', so nothing else has this form.
std::string TemporaryName(std::string_view name);
bool IsTemporaryName(std::string_view name);

// Writes `bytes` to a new temporary beside `path`, fsyncs it, renames it onto `path` and fsyncs
// the folder. On failure the temporary is removed and Error names `path` (kResourceExhausted for
// a full disk or quota, else kInternal).
void WriteFileDurably(const std::filesystem::path& path, std::string_view bytes);

// Writes several files into `dir` (created if missing) with one sync of the file system for all
// of them: each goes to a temporary, is renamed into place, and then syncfs() makes the data and
// the entries durable together. Until it returns a crash may leave a file renamed but empty, so
// callers record that the files exist only afterwards (the daemon's FinishJob). One journal
// commit instead of two fsyncs per file: it is most of the cost of finishing a short job.
void WriteFilesDurably(const std::filesystem::path& dir,
                       const std::vector<std::pair<std::string, std::string_view>>& files);

// Writes `bytes` at `offset` into `path` (created if missing), cuts the file at offset + size
// (so a tail left by an earlier, interrupted write goes) and fdatasyncs it (a new file's folder
// too). For records that grow by appending, with their length kept elsewhere. A file shorter
// than `offset` is an Error naming `path` (kFailedPrecondition): the bytes before would be a
// hole.
void WriteFileAtDurably(const std::filesystem::path& path, uint64_t offset, std::string_view bytes);

// Creates `dir` if missing (its parent must exist) and then fsyncs the parent, so the new entry
// survives a crash. Error names `dir`.
void CreateDirectoryDurably(const std::filesystem::path& dir);

// The whole file; nullopt if it does not exist. Error naming `path` for any other failure.
std::optional<std::string> ReadWholeFile(const std::filesystem::path& path);

// An exclusive flock on a file, held while this lives (the kernel drops it when the process
// dies, also by kill -9, so a crash never leaves the store locked). The file holds the holder's
// pid, for the message the next opener gets.
class DirLock {
 public:
  // Throws Error{kFailedPrecondition, path} if another open file holds the lock.
  explicit DirLock(const std::filesystem::path& path);
  ~DirLock();
  DirLock(const DirLock&) = delete;
  DirLock& operator=(const DirLock&) = delete;

 private:
  int fd_ = -1;
};

}  // namespace surfgrind::store::internal
