// The daemon's job store: workpieces, cells, programs, jobs and the audit log in one SQLite
// database (<dir>/surfgrind.db, WAL mode), and large artefacts as files beside it
// (<dir>/artefacts/<job id or workpiece>/<name>).
//
// What it promises, and why:
// - Durable acknowledgement. Every call that changes the database has committed when it returns,
//   and commits run with `PRAGMA synchronous=FULL`, which in WAL mode fsyncs the log on each
//   commit: a job CreateJob acknowledged survives kill -9 and power loss. The one exception is
//   SetJobProgress (see there), whose loss costs nothing.
// - Crash recovery is the daemon's loop over JobsToResume() at start: jobs left queued or running
//   by a crash are still in those states, so they run again.
// - Artefacts are written to a temporary in their folder, fsync'ed, renamed and the folder
//   fsync'ed, so a reader sees the whole old file, the whole new one, or none; temporaries left by
//   a crash are removed by the next Open.
// - Bad input (malformed ids, unknown jobs, illegal state changes, hostile names) gets a
//   surfgrind::Error naming the field and the reason; SQLite failures get Error{kInternal, or
//   kResourceExhausted when the disk or a size limit is full, <db path>, "<what>: <sqlite text>"};
//   file failures name the file. Nothing stored is changed by a call that throws (Prune aside:
//   see there).
//
// The store knows nothing of protobuf: specs, requests, programs and results are opaque byte
// strings (the daemon stores serialized messages). It is thread-safe: one connection, guarded by
// one mutex; artefact file I/O runs outside that mutex so large writes do not stall the database.
// One Store per directory: Open takes an exclusive lock on <dir>/surfgrind.lock, because two
// daemons on one store would both resume the same jobs.
#pragma once

#include <cstdint>
#include <filesystem>
#include <memory>
#include <optional>
#include <string>
#include <string_view>
#include <utility>
#include <vector>

#include "surfgrind/sim/error.h"

namespace surfgrind::store {

// The numbers are those of surfgrind.v1.JobState (service.proto), so the daemon casts directly.
enum class JobState : int {
  kQueued = 1,
  kRunning = 2,
  kSucceeded = 3,
  kFailed = 4,
  kCancelled = 5
};

const char* JobStateName(JobState state);  // "QUEUED", ... as in the proto
inline bool IsFinished(JobState s) { return s != JobState::kQueued && s != JobState::kRunning; }

// surfgrind.v1.Verdict.
inline constexpr int32_t kVerdictNone = 0;
inline constexpr int32_t kVerdictPass = 1;
inline constexpr int32_t kVerdictRejected = 2;

struct WorkpieceRecord {
  // The content address: a SHA-256 as 64 lowercase hex digits. What it covers is the caller's
  // choice (the daemon's covers the spec and the files it keeps beside it as artefacts of
  // WorkpieceArtefactOwner(id)), so the store checks its form, not its value.
  std::string id;
  std::string name;             // free text for people, not part of the id
  std::string spec;             // opaque bytes (empty in ListWorkpieces)
  int64_t created_unix_ms = 0;  // 0 on put: now
  int64_t size_bytes = 0;       // spec plus its files; 0 on put: spec.size()
};

struct CellRecord {
  std::string name;     // [A-Za-z0-9_.-]{1,64}, as the API's PutCellRequest
  int32_t version = 0;  // 1, 2, ...: a new one each time the spec changes
  std::string spec;     // opaque bytes (empty in ListCells / ListCellVersions)
  int64_t created_unix_ms = 0;
};

struct JobRecord {
  // [A-Za-z0-9_-]{1,64} (it names the job's artefact folder); empty on CreateJob: NewJobId().
  std::string id;
  std::string idempotency_key;  // empty: none; at most 512 bytes (128 UTF-8 characters)
  std::string request_sha256;   // hash of the submit request; required with an idempotency key
  std::string workpiece_id;     // a stored workpiece, or empty for an inline one
  std::string cell_name;        // a stored cell, or empty for an inline one
  int32_t cell_version = 0;     // with cell_name: an existing version (>= 1); else 0
  std::string program_sha256;   // Sha256Hex(program bytes), set by CreateJob
  std::string program_name;
  std::string request;  // opaque bytes: the resolved job (empty in ListJobs)
  JobState state = JobState::kQueued;
  int32_t verdict = kVerdictNone;
  int32_t attempts = 0;  // runs started (SetJobRunning calls)
  int64_t points_done = 0, points_total = 0;
  std::string error_code, error_message;  // set when FAILED: the gRPC code name and the text
  std::string result;                     // opaque bytes (empty in ListJobs)
  std::string submitted_by;
  int64_t created_unix_ms = 0, updated_unix_ms = 0, finished_unix_ms = 0;  // finished: 0 until
  bool cancel_requested = false;
  // The job's number for PLCs, set by CreateJob: 1, 2, ... in creation order, never reused
  // (0 only past 2^32 jobs, which a 32-bit register cannot name).
  uint32_t plc_number = 0;
  uint32_t plc_program = 0;  // the PLC program (PlcProgramRecord::number) it came from; 0: none
};

// A submission stored under a number for the cell PLC's Validate command.
struct PlcProgramRecord {
  uint32_t number = 0;  // 1 .. 2^32 - 1
  std::string program_name, program_sha256;
  std::string workpiece_id;     // a stored workpiece, or empty for an inline one
  std::string cell_name;        // a stored cell, or empty for an inline one
  int32_t cell_version = 0;     // 0: the latest at each Validate
  std::string request;          // opaque bytes (empty in ListPlcPrograms)
  int64_t updated_unix_ms = 0;  // 0 on put: now
  std::string updated_by;
};

struct AuditRecord {
  int64_t seq = 0;         // set by AppendAudit: 1, 2, ... never reused
  int64_t at_unix_ms = 0;  // 0 on append: now
  std::string who, peer, action /*"release", ...*/, job_id, program_sha256, outcome, reason;
};

// Empty strings and zero bounds mean "any". Times are creation times: since inclusive, until
// exclusive (as ListJobsRequest).
struct JobFilter {
  std::optional<JobState> state;
  std::string workpiece_id, cell_name, program_sha256;
  int64_t since_unix_ms = 0, until_unix_ms = 0;
};

// Retention, applied by Prune (the daemon calls it periodically and after a SIGHUP reload). Both
// limits apply to finished jobs only; queued and running jobs are never pruned, nor is the audit
// log. Negative values are refused.
struct StoreOptions {
  int64_t max_finished_jobs = 0;  // keep the most recently finished N; 0: no limit
  int64_t max_age_ms = 0;         // drop jobs finished longer ago than this; 0: no limit
};

// ListJobs page sizes, as ListJobsRequest: 0 asks for the default; more than the maximum is an
// error, not a silent clamp.
inline constexpr int kDefaultPageSize = 50;
inline constexpr int kMaxPageSize = 1000;

class Store {
 public:
  // Opens <dir>/surfgrind.db (creating it, <dir> and <dir>/artefacts/ if missing) and removes
  // artefact temporaries a crash left behind. A new database gets the current schema; an
  // existing one must carry this schema version (`PRAGMA user_version`). Errors name the path:
  // a file that is not a SQLite database, or a SQLite database that is not a store, is refused
  // untouched (kInternal / kFailedPrecondition); a store already open elsewhere is
  // kFailedPrecondition naming the lock file; bad options are kInvalidArgument.
  static std::unique_ptr<Store> Open(const std::filesystem::path& dir, StoreOptions options = {});
  ~Store();
  Store(const Store&) = delete;
  Store& operator=(const Store&) = delete;

  const std::filesystem::path& dir() const;
  const std::filesystem::path& db_path() const;

  // --- Workpieces: content-addressed, idempotent by id.
  // Stores the workpiece; false if that id is stored already (a no-op: the first name stays).
  // kInvalidArgument for an id that is not a SHA-256 ("workpieceId") or a size_bytes below the
  // spec's size ("sizeBytes").
  bool PutWorkpiece(const WorkpieceRecord& workpiece);
  std::optional<WorkpieceRecord> GetWorkpiece(const std::string& id);
  std::vector<WorkpieceRecord> ListWorkpieces();  // oldest first, without spec bytes

  // --- Cells: named and versioned.
  // Stores `spec` as version latest + 1 if it differs from the latest version's spec (or as
  // version 1 for a new name), else returns the latest unchanged. Only the latest counts: going
  // back to an older spec makes a new version, so versions always increase with time.
  CellRecord PutCell(const std::string& name, const std::string& spec);
  // version 0: the latest. nullopt if the name or the version is not stored.
  std::optional<CellRecord> GetCell(const std::string& name, int32_t version = 0);
  // The latest version of each name, by name, without spec bytes (as ListCellsResponse).
  std::vector<CellRecord> ListCells();
  // Every version of one name, oldest first, without spec bytes.
  std::vector<CellRecord> ListCellVersions(const std::string& name);

  // --- Programs and jobs.
  // Stores a new queued job and its program (content-addressed, stored once), durable when it
  // returns. Of `job`, the store keeps id (or makes one), idempotency_key, request_sha256,
  // workpiece_id, cell_name, cell_version, program_name, request, points_total, submitted_by,
  // plc_program and created_unix_ms (0: now); it assigns plc_number, computes program_sha256 (a
  // non-empty given one must match) and starts every other field afresh. References are checked: an
  // unknown workpiece, cell or cell version is kNotFound naming "workpieceId", "cellName" or
  // "cellVersion". If the idempotency key is already used: the same request_sha256 returns the
  // existing job with *existing = true (nothing written); a different one throws
  // Error{kFailedPrecondition, "idempotencyKey", "... was used for a different request (job
  // <id>)"}. A key is remembered as long as its job is retained. `existing` may be null. Returns
  // the stored record, request bytes included.
  JobRecord CreateJob(JobRecord job, const std::string& program_bytes, bool* existing = nullptr);
  std::optional<std::string> GetProgram(const std::string& sha256);
  std::optional<JobRecord> GetJob(const std::string& id);  // with request and result bytes
  // The id of the job with this PLC number; nullopt if there is none (or it was pruned).
  std::optional<std::string> JobIdOfPlcNumber(uint32_t number);

  // State changes. Each names the job as "jobId": kNotFound for an unknown id, and
  // kFailedPrecondition for a change that the job's state refuses (the message says the state).
  // Queued or running -> running, attempts + 1, points_done back to 0 (a run starts afresh; a
  // job found running after a restart is started again this way).
  void SetJobRunning(const std::string& id);
  // Records progress of a running job; false (and nothing written) if the job is not running,
  // since a worker may report after the job was finished or requeued. 0 <= done <= total, else
  // kInvalidArgument. Cheap: committed without fsync (the WAL stays consistent and the next
  // durable commit syncs it), because progress lost in a power cut is recomputed by the rerun.
  bool SetJobProgress(const std::string& id, int64_t done, int64_t total);
  // Sets cancel_requested on a queued or running job (true); false for a finished job, which is
  // left as it is (CancelJob is idempotent). Ending the job is the daemon's FinishJob.
  bool RequestCancel(const std::string& id);
  // Queued or running -> `state`, which must be kSucceeded, kFailed or kCancelled
  // (kInvalidArgument "state" otherwise); verdict 0..2. Finishing twice is kFailedPrecondition.
  void FinishJob(const std::string& id, JobState state, int32_t verdict, const std::string& result,
                 const std::string& error_code, const std::string& error_message);
  // Running (or queued) -> queued, points_done back to 0, attempts kept: used at shutdown for the
  // jobs that were interrupted.
  void RequeueJob(const std::string& id);

  // Newest first by (created_unix_ms, id). page_size 0: kDefaultPageSize; negative or above
  // kMaxPageSize: kInvalidArgument "pageSize". page_token: empty for the first page, else a
  // next_page_token from an earlier call (a malformed one is kInvalidArgument "pageToken").
  // Paging is by key, not offset, so jobs created or pruned between pages never make a job
  // appear twice or be skipped. *next_page_token is empty on the last page. Records without
  // request and result bytes.
  std::vector<JobRecord> ListJobs(const JobFilter& filter, int page_size,
                                  const std::string& page_token, std::string* next_page_token);
  // How many jobs match (e.g. the jobs-by-state gauges at start), without reading them.
  int64_t CountJobs(const JobFilter& filter);
  // Queued and running jobs, oldest first (the order they were submitted), with request bytes.
  std::vector<JobRecord> JobsToResume();

  // --- PLC programs: replaced by number, durable when PutPlcProgram returns. References are
  // checked: an unknown workpiece is kNotFound "workpieceId", an unknown cell "cellName" (or
  // "cellVersion" for a missing version); number 0 is kInvalidArgument "number". Returns what
  // was stored (updated_unix_ms filled in). Never pruned: they are the cell's configuration.
  PlcProgramRecord PutPlcProgram(PlcProgramRecord program);
  std::optional<PlcProgramRecord> GetPlcProgram(uint32_t number);  // with the request
  std::vector<PlcProgramRecord> ListPlcPrograms();                 // by number, without requests
  bool DeletePlcProgram(uint32_t number);                          // false: there was none

  // --- Audit log: append-only and durable when AppendAudit returns. Never pruned: it is the
  // record of every release and refusal, so it outlives the jobs it names (job_id is therefore
  // not a reference to the jobs table).
  int64_t AppendAudit(AuditRecord record);                             // returns the seq
  std::vector<AuditRecord> ListAudit(const std::string& job_id = "");  // by seq; "": all

  // --- Artefacts: <dir>/artefacts/<owner>/<name>.
  // The owner is a job id (its results: surfels, error map, ...) or WorkpieceArtefactOwner(id)
  // (a workpiece's uploaded files). Names are 1 to 200 bytes with no '/', no NUL or control
  // character, and no leading '.' (which rules out "." and ".." and keeps the temporaries' names
  // apart). Violations are kInvalidArgument naming "artefactName", or "jobId" for an owner that
  // is neither form.
  // Writes atomically (see the top of this file) and returns the path. A job owner must exist
  // (kNotFound "jobId"), so no job artefact is written that retention could not find; a
  // workpiece's files may come before its record (so that a record never names missing files).
  std::filesystem::path WriteArtefact(const std::string& owner, const std::string& name,
                                      std::string_view bytes);
  // Several artefacts of one owner with one sync for all (see WriteArtefact for the names):
  // durable when it returns, but until then a crash may leave one renamed and empty, so record
  // that they exist only after this returns.
  void WriteArtefacts(const std::string& owner,
                      const std::vector<std::pair<std::string, std::string_view>>& files);
  // Writes `bytes` at `offset` into one artefact (created if missing), cuts it there and syncs
  // it: for a record that grows by appending (the live mode's live.csv), whose valid length
  // the caller keeps in another artefact written after this returns. A tail past `offset` (an
  // interrupted earlier write) is cut; an artefact shorter than `offset` is kFailedPrecondition.
  void WriteArtefactAt(const std::string& owner, const std::string& name, uint64_t offset,
                       std::string_view bytes);
  // nullopt if there is no such artefact.
  std::optional<std::string> ReadArtefact(const std::string& owner, const std::string& name);
  // Where the artefact is (or would be), for streaming it or for writers of their own (which
  // then see to atomicity themselves); checks the names, not the file.
  std::filesystem::path ArtefactPath(const std::string& owner, const std::string& name) const;

  // --- Retention.
  // Deletes the finished jobs beyond options.max_finished_jobs (keeping the most recently
  // finished) and those finished more than options.max_age_ms before now_unix_ms, then the
  // programs no job uses any more, then the deleted jobs' artefact folders (and any job folder
  // whose job no longer exists, which a crash during an earlier Prune can leave). Never touches
  // queued or running jobs, workpieces or their files, cells or the audit log. Returns the
  // number of jobs deleted. A folder that cannot be removed is an Error naming it, thrown after
  // the jobs are deleted; the next Prune removes it.
  int64_t Prune(int64_t now_unix_ms);
  void set_options(StoreOptions options);  // e.g. on SIGHUP; kInvalidArgument if negative
  StoreOptions options() const;

 private:
  struct Impl;
  explicit Store(std::unique_ptr<Impl> impl);
  std::unique_ptr<Impl> impl_;
};

// The artefact owner of a workpiece's files: "workpiece-" + its id. It is longer than any job id,
// so the two never collide.
std::string WorkpieceArtefactOwner(const std::string& workpiece_id);

// A new job id: "j-" and 16 hex digits from std::random_device (64 bits, so collisions are
// negligible; CreateJob still draws again on one).
std::string NewJobId();

}  // namespace surfgrind::store
