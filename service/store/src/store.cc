#include "surfgrind/store/store.h"

#include <charconv>
#include <chrono>
#include <mutex>
#include <random>
#include <set>
#include <system_error>
#include <utility>

#include "files.h"
#include "sqlite.h"
#include "surfgrind/store/sha256.h"

namespace surfgrind::store {

using internal::Db;
using internal::Query;
using internal::Statement;
using internal::Transaction;

namespace {

// Version 1 is the first schema; version 2 adds the PLC tables (kSchemaV2), and Open migrates a
// version 1 store to it. Any other version is refused rather than guessed at.
constexpr int kSchemaVersion = 2;

// Blobs are opaque bytes from the daemon. Optional references are NULL, not "", so the foreign
// keys skip them (an inline workpiece or cell has no row to point at). state and verdict carry
// the proto's numbers. The audit table references nothing: it must outlive pruned jobs.
constexpr const char* kSchema = R"sql(
CREATE TABLE workpieces (
  id TEXT PRIMARY KEY NOT NULL,
  name TEXT NOT NULL,
  spec BLOB NOT NULL,
  size_bytes INTEGER NOT NULL,
  created_unix_ms INTEGER NOT NULL
);
CREATE INDEX workpieces_by_created ON workpieces (created_unix_ms, id);
CREATE TABLE cells (
  name TEXT NOT NULL,
  version INTEGER NOT NULL CHECK (version >= 1),
  spec BLOB NOT NULL,
  created_unix_ms INTEGER NOT NULL,
  PRIMARY KEY (name, version)
);
CREATE TABLE programs (
  sha256 TEXT PRIMARY KEY NOT NULL,
  bytes BLOB NOT NULL,
  created_unix_ms INTEGER NOT NULL
);
CREATE TABLE jobs (
  id TEXT PRIMARY KEY NOT NULL,
  idempotency_key TEXT,
  request_sha256 TEXT NOT NULL,
  workpiece_id TEXT REFERENCES workpieces (id),
  cell_name TEXT,
  cell_version INTEGER,
  program_sha256 TEXT NOT NULL REFERENCES programs (sha256),
  program_name TEXT NOT NULL,
  request BLOB NOT NULL,
  state INTEGER NOT NULL CHECK (state BETWEEN 1 AND 5),
  verdict INTEGER NOT NULL CHECK (verdict BETWEEN 0 AND 2),
  attempts INTEGER NOT NULL,
  points_done INTEGER NOT NULL,
  points_total INTEGER NOT NULL,
  error_code TEXT NOT NULL,
  error_message TEXT NOT NULL,
  result BLOB NOT NULL,
  submitted_by TEXT NOT NULL,
  created_unix_ms INTEGER NOT NULL,
  updated_unix_ms INTEGER NOT NULL,
  finished_unix_ms INTEGER NOT NULL,
  cancel_requested INTEGER NOT NULL,
  FOREIGN KEY (cell_name, cell_version) REFERENCES cells (name, version)
);
CREATE UNIQUE INDEX jobs_by_idempotency_key ON jobs (idempotency_key)
  WHERE idempotency_key IS NOT NULL;
CREATE INDEX jobs_by_created ON jobs (created_unix_ms, id);
CREATE INDEX jobs_by_state ON jobs (state, created_unix_ms, id);
CREATE INDEX jobs_by_program ON jobs (program_sha256);
CREATE INDEX jobs_by_workpiece ON jobs (workpiece_id);
CREATE INDEX jobs_by_cell ON jobs (cell_name, cell_version);
CREATE TABLE audit (
  seq INTEGER PRIMARY KEY AUTOINCREMENT,
  at_unix_ms INTEGER NOT NULL,
  who TEXT NOT NULL,
  peer TEXT NOT NULL,
  action TEXT NOT NULL,
  job_id TEXT NOT NULL,
  program_sha256 TEXT NOT NULL,
  outcome TEXT NOT NULL,
  reason TEXT NOT NULL
);
CREATE INDEX audit_by_job ON audit (job_id, seq);
)sql";

// Version 2: what the cell PLC needs, whose registers hold 32-bit numbers, not ids. job_plc gives
// every job a number (AUTOINCREMENT: increasing, never reused, and unlike a rowid kept by VACUUM)
// and the stored PLC program it was validated from (0: none); its rows go with their job.
// plc_programs holds submissions stored under a number for the PLC's Validate command; the cell
// is referenced by name and version (0: the latest at each Validate), so it has no foreign key.
constexpr const char* kSchemaV2 = R"sql(
CREATE TABLE job_plc (
  number INTEGER PRIMARY KEY AUTOINCREMENT,
  job_id TEXT NOT NULL UNIQUE REFERENCES jobs (id) ON DELETE CASCADE,
  plc_program INTEGER NOT NULL CHECK (plc_program BETWEEN 0 AND 4294967295)
);
CREATE TABLE plc_programs (
  number INTEGER PRIMARY KEY CHECK (number BETWEEN 1 AND 4294967295),
  program_name TEXT NOT NULL,
  program_sha256 TEXT NOT NULL,
  workpiece_id TEXT REFERENCES workpieces (id),
  cell_name TEXT,
  cell_version INTEGER NOT NULL CHECK (cell_version >= 0),
  request BLOB NOT NULL,
  updated_unix_ms INTEGER NOT NULL,
  updated_by TEXT NOT NULL
);
INSERT INTO job_plc (job_id, plc_program) SELECT id, 0 FROM jobs ORDER BY created_unix_ms, id;
)sql";

// The job columns ReadJob reads, in its order; the listings leave out the two blobs at the end.
#define SURFGRIND_JOB_COLUMNS                                                                    \
  "id, idempotency_key, request_sha256, workpiece_id, cell_name, cell_version, program_sha256, " \
  "program_name, state, verdict, attempts, points_done, points_total, error_code, "              \
  "error_message, submitted_by, created_unix_ms, updated_unix_ms, finished_unix_ms, "            \
  "cancel_requested, "                                                                           \
  "(SELECT number FROM job_plc WHERE job_plc.job_id = jobs.id), "                                \
  "(SELECT plc_program FROM job_plc WHERE job_plc.job_id = jobs.id)"
#define SURFGRIND_JOB_COLUMNS_WITH_BYTES SURFGRIND_JOB_COLUMNS ", request, result"
// A JobFilter as parameters ?1 to ?6 (BindFilter); NULL means "any".
#define SURFGRIND_JOB_FILTER                                                    \
  "(?1 IS NULL OR state = ?1) AND (?2 IS NULL OR workpiece_id = ?2) AND "       \
  "(?3 IS NULL OR cell_name = ?3) AND (?4 IS NULL OR program_sha256 = ?4) AND " \
  "(?5 IS NULL OR created_unix_ms >= ?5) AND (?6 IS NULL OR created_unix_ms < ?6)"
constexpr int kJobRequestColumn = 22;
constexpr int kJobResultColumn = 23;

constexpr size_t kMaxIdempotencyKeyBytes = 512;  // the API's 128 characters, 4 bytes each at most
constexpr size_t kMaxJobIdBytes = 64;
constexpr size_t kMaxCellNameBytes = 64;
constexpr size_t kMaxArtefactNameBytes = 200;  // leaves room in NAME_MAX for the temporary's affix

int64_t NowUnixMs() {
  return std::chrono::duration_cast<std::chrono::milliseconds>(
             std::chrono::system_clock::now().time_since_epoch())
      .count();
}

// A value from a caller, fit for a message: quoted, control and non-ASCII bytes escaped, long
// ones cut, so a hostile name cannot forge log lines or flood them.
std::string Quoted(std::string_view s) {
  static constexpr char kHex[] = "0123456789abcdef";
  std::string out = "\"";
  const size_t shown = std::min<size_t>(s.size(), 80);
  for (size_t i = 0; i < shown; ++i) {
    const auto c = static_cast<unsigned char>(s[i]);
    if (c == '"' || c == '\\') {
      out += '\\';
      out += static_cast<char>(c);
    } else if (c < 0x20 || c >= 0x7f) {
      out += "\\x";
      out += kHex[c >> 4];
      out += kHex[c & 0xf];
    } else {
      out += static_cast<char>(c);
    }
  }
  out += '"';
  if (shown < s.size()) out += " (" + std::to_string(s.size()) + " bytes, cut)";
  return out;
}

bool IsIdChar(char c) {
  return (c >= 'a' && c <= 'z') || (c >= 'A' && c <= 'Z') || (c >= '0' && c <= '9') || c == '-' ||
         c == '_';
}

bool IsValidJobId(std::string_view id) {
  if (id.empty() || id.size() > kMaxJobIdBytes) return false;
  for (const char c : id) {
    if (!IsIdChar(c)) return false;
  }
  return true;
}

void CheckJobId(std::string_view id) {
  if (!IsValidJobId(id)) {
    ThrowInvalid("jobId", Quoted(id) + " is not a job id: expected 1 to " +
                              std::to_string(kMaxJobIdBytes) + " of A-Z a-z 0-9 - _");
  }
}

constexpr std::string_view kWorkpieceOwnerPrefix = "workpiece-";

bool IsWorkpieceOwner(std::string_view owner) {
  return owner.starts_with(kWorkpieceOwnerPrefix) &&
         IsSha256Hex(owner.substr(kWorkpieceOwnerPrefix.size()));
}

// An artefact folder's name: a job id or a workpiece's owner, never anything that could leave
// the artefacts folder.
void CheckArtefactOwner(std::string_view owner) {
  if (!IsValidJobId(owner) && !IsWorkpieceOwner(owner)) {
    ThrowInvalid("jobId", Quoted(owner) + " is neither a job id (1 to " +
                              std::to_string(kMaxJobIdBytes) +
                              " of A-Z a-z 0-9 - _) nor workpiece-<sha256>");
  }
}

void CheckCellName(std::string_view name) {
  bool ok = !name.empty() && name.size() <= kMaxCellNameBytes;
  for (const char c : name) ok = ok && (IsIdChar(c) || c == '.');
  if (!ok) {
    ThrowInvalid("cellName", Quoted(name) + " is not a cell name: expected 1 to " +
                                 std::to_string(kMaxCellNameBytes) + " of A-Z a-z 0-9 _ . -");
  }
}

void CheckArtefactName(std::string_view name) {
  const auto fail = [&](const std::string& why) {
    ThrowInvalid("artefactName", Quoted(name) + " " + why);
  };
  if (name.empty()) fail("is empty");
  if (name.size() > kMaxArtefactNameBytes) {
    fail("is longer than " + std::to_string(kMaxArtefactNameBytes) + " bytes");
  }
  if (name.find('/') != std::string_view::npos) fail("contains '/': names cannot leave the folder");
  if (name[0] == '.') fail("starts with '.' (\".\", \"..\" and temporaries)");
  for (const char c : name) {
    const auto u = static_cast<unsigned char>(c);
    if (u < 0x20 || u == 0x7f) fail("contains a control character");
  }
}

void CheckNonNegative(int64_t value, const char* where) {
  if (value < 0) ThrowInvalid(where, "is " + std::to_string(value) + ", expected >= 0");
}

void CheckOptions(const StoreOptions& options) {
  CheckNonNegative(options.max_finished_jobs, "maxFinishedJobs");
  CheckNonNegative(options.max_age_ms, "maxAgeMs");
}

JobRecord ReadJob(const Query& q, bool with_bytes) {
  JobRecord job;
  job.id = q.Text(0);
  job.idempotency_key = q.Text(1);
  job.request_sha256 = q.Text(2);
  job.workpiece_id = q.Text(3);
  job.cell_name = q.Text(4);
  job.cell_version = static_cast<int32_t>(q.Int(5));
  job.program_sha256 = q.Text(6);
  job.program_name = q.Text(7);
  job.state = static_cast<JobState>(q.Int(8));  // the CHECK constraint keeps it in 1..5
  job.verdict = static_cast<int32_t>(q.Int(9));
  job.attempts = static_cast<int32_t>(q.Int(10));
  job.points_done = q.Int(11);
  job.points_total = q.Int(12);
  job.error_code = q.Text(13);
  job.error_message = q.Text(14);
  job.submitted_by = q.Text(15);
  job.created_unix_ms = q.Int(16);
  job.updated_unix_ms = q.Int(17);
  job.finished_unix_ms = q.Int(18);
  job.cancel_requested = q.Int(19) != 0;
  // A number beyond 32 bits (after 4 billion jobs) cannot be named by a PLC: shown as none.
  const int64_t number = q.Int(20);
  job.plc_number = number > 0 && number <= UINT32_MAX ? static_cast<uint32_t>(number) : 0;
  job.plc_program = static_cast<uint32_t>(q.Int(21));  // CHECK: 0 .. 2^32 - 1
  if (with_bytes) {
    job.request = q.Blob(kJobRequestColumn);
    job.result = q.Blob(kJobResultColumn);
  }
  return job;
}

void CheckFilter(const JobFilter& filter) {
  if (filter.state && (static_cast<int>(*filter.state) < static_cast<int>(JobState::kQueued) ||
                       static_cast<int>(*filter.state) > static_cast<int>(JobState::kCancelled))) {
    ThrowInvalid("state", "is " + std::to_string(static_cast<int>(*filter.state)) +
                              ", expected 1 to 5 or none");
  }
  CheckNonNegative(filter.since_unix_ms, "sinceUnixMs");
  CheckNonNegative(filter.until_unix_ms, "untilUnixMs");
  if (filter.until_unix_ms != 0 && filter.until_unix_ms <= filter.since_unix_ms) {
    ThrowInvalid("untilUnixMs", "is " + std::to_string(filter.until_unix_ms) +
                                    ", expected more than sinceUnixMs " +
                                    std::to_string(filter.since_unix_ms));
  }
}

// Binds SURFGRIND_JOB_FILTER's parameters: an empty or zero field is NULL, "any".
void BindFilter(Query& q, const JobFilter& filter) {
  if (filter.state) {
    q.Bind(1, static_cast<int64_t>(*filter.state));
  } else {
    q.BindNull(1);
  }
  q.BindTextOrNull(2, filter.workpiece_id)
      .BindTextOrNull(3, filter.cell_name)
      .BindTextOrNull(4, filter.program_sha256);
  if (filter.since_unix_ms != 0) {
    q.Bind(5, filter.since_unix_ms);
  } else {
    q.BindNull(5);
  }
  if (filter.until_unix_ms != 0) {
    q.Bind(6, filter.until_unix_ms);
  } else {
    q.BindNull(6);
  }
}

// The token names the last job of a page by its sort key; the next page starts below it.
std::string EncodePageToken(const JobRecord& last) {
  return std::to_string(last.created_unix_ms) + "." + last.id;
}

std::pair<int64_t, std::string> DecodePageToken(const std::string& token) {
  const size_t dot = token.find('.');
  int64_t created = 0;
  bool ok = dot != std::string::npos && dot > 0;
  if (ok) {
    const auto [end, ec] = std::from_chars(token.data(), token.data() + dot, created);
    ok = ec == std::errc() && end == token.data() + dot && created >= 0;
  }
  std::string id = ok ? token.substr(dot + 1) : std::string();
  if (!ok || !IsValidJobId(id)) {
    ThrowInvalid("pageToken", Quoted(token) + " is not a token that ListJobs returned");
  }
  return {created, std::move(id)};
}

// Runs a pragma (or any one-row query) before the statements exist and returns its first column.
std::string QueryText(Db& db, const char* sql, std::string_view what) {
  sqlite3_stmt* stmt = nullptr;
  int rc = sqlite3_prepare_v2(db.get(), sql, -1, &stmt, nullptr);
  if (rc != SQLITE_OK) {
    sqlite3_finalize(stmt);
    db.Fail(rc, what);
  }
  rc = sqlite3_step(stmt);
  std::string value;
  if (rc == SQLITE_ROW) {
    const auto* text = sqlite3_column_text(stmt, 0);
    if (text != nullptr) value = reinterpret_cast<const char*>(text);
  }
  sqlite3_finalize(stmt);
  if (rc != SQLITE_ROW && rc != SQLITE_DONE) db.Fail(rc, what);
  return value;
}

// Sets the connection up and brings the file to the current schema. Returns the schema version.
int InitDatabase(Db& db) {
  // Another process (the sqlite3 shell, a backup) may hold the file for a moment.
  sqlite3_busy_timeout(db.get(), 5000);
  // The first statement reads the file, so a file that is not a database is refused here, before
  // anything could be written to it.
  const std::string mode = QueryText(db, "PRAGMA journal_mode=WAL", "cannot be read as a database");
  if (mode != "wal") {
    throw Error(ErrorCode::kInternal, db.path(),
                "cannot use write-ahead logging (journal mode stayed \"" + mode +
                    "\"; a filesystem without shared memory?)");
  }
  // FULL: in WAL mode this fsyncs the log at every commit, which is what makes an acknowledged
  // submission survive a power cut (NORMAL would only survive a process crash).
  db.Exec("PRAGMA synchronous=FULL", "set synchronous");
  db.Exec("PRAGMA foreign_keys=ON", "enable foreign keys");
  if (QueryText(db, "PRAGMA foreign_keys", "read foreign_keys") != "1") {
    throw Error(ErrorCode::kInternal, db.path(), "this SQLite cannot enforce foreign keys");
  }
  const int version = std::stoi(QueryText(db, "PRAGMA user_version", "read the schema version"));
  if (version == 0) {
    if (QueryText(db, "SELECT count(*) FROM sqlite_master", "read the schema") != "0") {
      throw Error(ErrorCode::kFailedPrecondition, db.path(),
                  "is a SQLite database but not a surfgrind store (it has tables but no schema "
                  "version); refusing to touch it");
    }
    Transaction tx(db);
    db.Exec(kSchema, "create the schema");
    db.Exec(kSchemaV2, "create the schema");
    db.Exec("PRAGMA user_version=2", "set the schema version");
    tx.Commit();
    return kSchemaVersion;
  }
  if (version == 1) {
    // One transaction: a crash during the migration leaves the version 1 store as it was.
    Transaction tx(db);
    db.Exec(kSchemaV2, "migrate the schema from version 1 to 2");
    db.Exec("PRAGMA user_version=2", "set the schema version");
    tx.Commit();
    return kSchemaVersion;
  }
  if (version != kSchemaVersion) {
    throw Error(
        ErrorCode::kFailedPrecondition, db.path(),
        "has store schema version " + std::to_string(version) + "; this surfgrind reads version " +
            std::to_string(kSchemaVersion) +
            (version > kSchemaVersion ? " (the store was written by a newer surfgrind)" : ""));
  }
  return version;
}

std::filesystem::path CreateStoreDirectory(const std::filesystem::path& dir) {
  if (dir.empty()) ThrowInvalid("store directory", "is empty");
  std::error_code ec;
  std::filesystem::create_directories(dir, ec);
  if (ec) {
    throw Error(
        ec == std::errc::no_space_on_device ? ErrorCode::kResourceExhausted : ErrorCode::kInternal,
        dir.string(), "cannot be created: " + ec.message());
  }
  if (!std::filesystem::is_directory(dir, ec)) {
    throw Error(ErrorCode::kInternal, dir.string(), "is not a directory");
  }
  internal::CreateDirectoryDurably(dir / "artefacts");
  return dir;
}

}  // namespace

const char* JobStateName(JobState state) {
  switch (state) {
    case JobState::kQueued:
      return "QUEUED";
    case JobState::kRunning:
      return "RUNNING";
    case JobState::kSucceeded:
      return "SUCCEEDED";
    case JobState::kFailed:
      return "FAILED";
    case JobState::kCancelled:
      return "CANCELLED";
  }
  return "JOB_STATE_UNSPECIFIED";
}

std::string NewJobId() { return "j-" + internal::RandomHex(8); }

std::string WorkpieceArtefactOwner(const std::string& workpiece_id) {
  std::string owner(kWorkpieceOwnerPrefix);
  owner += workpiece_id;
  return owner;
}

struct Store::Impl {
  Impl(const std::filesystem::path& directory, StoreOptions store_options)
      : dir(CreateStoreDirectory(directory)),
        db_path(dir / "surfgrind.db"),
        artefacts(dir / "artefacts"),
        lock(dir / "surfgrind.lock"),
        db(db_path.string()),
        schema_version(InitDatabase(db)),
        options(store_options) {}

  const std::filesystem::path dir, db_path, artefacts;
  // Declared before the database, so it is taken before the file is opened and released after.
  internal::DirLock lock;
  Db db;
  int schema_version;
  std::mutex mu;  // guards the connection, its statements and options
  StoreOptions options;

  // clang-format off
  Statement put_workpiece{db,
      "INSERT INTO workpieces (id, name, spec, size_bytes, created_unix_ms) VALUES (?1, ?2, ?3, "
      "?4, ?5) ON CONFLICT (id) DO NOTHING"};
  Statement get_workpiece{db,
      "SELECT id, name, spec, size_bytes, created_unix_ms FROM workpieces WHERE id = ?1"};
  Statement workpiece_exists{db, "SELECT 1 FROM workpieces WHERE id = ?1"};
  Statement list_workpieces{db,
      "SELECT id, name, size_bytes, created_unix_ms FROM workpieces ORDER BY created_unix_ms, id"};

  Statement get_cell{db,
      "SELECT name, version, spec, created_unix_ms FROM cells WHERE name = ?1 AND "
      "(?2 = 0 OR version = ?2) ORDER BY version DESC LIMIT 1"};
  Statement insert_cell{db,
      "INSERT INTO cells (name, version, spec, created_unix_ms) VALUES (?1, ?2, ?3, ?4)"};
  // SQLite takes the bare columns of a max() aggregate from the row holding the maximum.
  Statement list_cells{db,
      "SELECT name, max(version), created_unix_ms FROM cells GROUP BY name ORDER BY name"};
  Statement list_cell_versions{db,
      "SELECT name, version, created_unix_ms FROM cells WHERE name = ?1 ORDER BY version"};

  Statement insert_program{db,
      "INSERT INTO programs (sha256, bytes, created_unix_ms) VALUES (?1, ?2, ?3) "
      "ON CONFLICT (sha256) DO NOTHING"};
  Statement get_program{db, "SELECT bytes FROM programs WHERE sha256 = ?1"};

  Statement job_by_key{db, "SELECT id, request_sha256 FROM jobs WHERE idempotency_key = ?1"};
  Statement job_state{db, "SELECT state FROM jobs WHERE id = ?1"};
  Statement insert_job{db,
      "INSERT INTO jobs (id, idempotency_key, request_sha256, workpiece_id, cell_name, "
      "cell_version, program_sha256, program_name, request, state, verdict, attempts, "
      "points_done, points_total, error_code, error_message, result, submitted_by, "
      "created_unix_ms, updated_unix_ms, finished_unix_ms, cancel_requested) VALUES (?1, ?2, ?3, "
      "?4, ?5, ?6, ?7, ?8, ?9, 1, 0, 0, 0, ?10, '', '', x'', ?11, ?12, ?13, 0, 0)"};
  Statement get_job{db, "SELECT " SURFGRIND_JOB_COLUMNS_WITH_BYTES " FROM jobs WHERE id = ?1"};
  Statement insert_job_plc{db, "INSERT INTO job_plc (job_id, plc_program) VALUES (?1, ?2)"};
  Statement job_of_plc_number{db, "SELECT job_id FROM job_plc WHERE number = ?1"};

  Statement put_plc_program{db,
      "INSERT INTO plc_programs (number, program_name, program_sha256, workpiece_id, cell_name, "
      "cell_version, request, updated_unix_ms, updated_by) VALUES (?1, ?2, ?3, ?4, ?5, ?6, ?7, "
      "?8, ?9) ON CONFLICT (number) DO UPDATE SET program_name = ?2, program_sha256 = ?3, "
      "workpiece_id = ?4, cell_name = ?5, cell_version = ?6, request = ?7, updated_unix_ms = ?8, "
      "updated_by = ?9"};
  Statement get_plc_program{db,
      "SELECT number, program_name, program_sha256, workpiece_id, cell_name, cell_version, "
      "updated_unix_ms, updated_by, request FROM plc_programs WHERE number = ?1"};
  Statement list_plc_programs{db,
      "SELECT number, program_name, program_sha256, workpiece_id, cell_name, cell_version, "
      "updated_unix_ms, updated_by FROM plc_programs ORDER BY number"};
  Statement delete_plc_program{db, "DELETE FROM plc_programs WHERE number = ?1"};

  Statement set_running{db,
      "UPDATE jobs SET state = 2, attempts = attempts + 1, points_done = 0, updated_unix_ms = ?2 "
      "WHERE id = ?1 AND state IN (1, 2)"};
  Statement set_progress{db,
      "UPDATE jobs SET points_done = ?2, points_total = ?3, updated_unix_ms = ?4 "
      "WHERE id = ?1 AND state = 2"};
  Statement request_cancel{db,
      "UPDATE jobs SET cancel_requested = 1, updated_unix_ms = ?2 "
      "WHERE id = ?1 AND state IN (1, 2)"};
  Statement finish_job{db,
      "UPDATE jobs SET state = ?2, verdict = ?3, result = ?4, error_code = ?5, "
      "error_message = ?6, finished_unix_ms = ?7, updated_unix_ms = ?7 "
      "WHERE id = ?1 AND state IN (1, 2)"};
  Statement requeue_job{db,
      "UPDATE jobs SET state = 1, points_done = 0, updated_unix_ms = ?2 "
      "WHERE id = ?1 AND state IN (1, 2)"};

  // The key condition pages below the previous page's last job.
  Statement list_jobs{db,
      "SELECT " SURFGRIND_JOB_COLUMNS " FROM jobs WHERE " SURFGRIND_JOB_FILTER
      " AND (?7 IS NULL OR (created_unix_ms, id) < (?7, ?8)) "
      "ORDER BY created_unix_ms DESC, id DESC LIMIT ?9"};
  Statement count_jobs{db, "SELECT count(*) FROM jobs WHERE " SURFGRIND_JOB_FILTER};
  Statement jobs_to_resume{db,
      "SELECT " SURFGRIND_JOB_COLUMNS_WITH_BYTES " FROM jobs WHERE state IN (1, 2) "
      "ORDER BY created_unix_ms, id"};

  Statement insert_audit{db,
      "INSERT INTO audit (at_unix_ms, who, peer, action, job_id, program_sha256, outcome, reason) "
      "VALUES (?1, ?2, ?3, ?4, ?5, ?6, ?7, ?8)"};
  Statement list_audit{db,
      "SELECT seq, at_unix_ms, who, peer, action, job_id, program_sha256, outcome, reason "
      "FROM audit WHERE (?1 IS NULL OR job_id = ?1) ORDER BY seq"};

  Statement finished_before{db, "SELECT id FROM jobs WHERE state >= 3 AND finished_unix_ms < ?1"};
  Statement finished_beyond{db,
      "SELECT id FROM jobs WHERE state >= 3 "
      "ORDER BY finished_unix_ms DESC, created_unix_ms DESC, id DESC LIMIT -1 OFFSET ?1"};
  Statement delete_job{db, "DELETE FROM jobs WHERE id = ?1"};
  Statement delete_unused_programs{db,
      "DELETE FROM programs WHERE NOT EXISTS "
      "(SELECT 1 FROM jobs WHERE jobs.program_sha256 = programs.sha256)"};

  Statement sync_normal{db, "PRAGMA synchronous=NORMAL"};
  Statement sync_full{db, "PRAGMA synchronous=FULL"};
  // clang-format on

  // Runs one statement's commit without fsync (with mu held). FULL is back before anything else
  // can commit, also when the statement throws: every later acknowledgement depends on it.
  // Returns whether the statement changed a row.
  template <class Bind>
  bool RunWithoutFsync(Statement& statement, Bind&& bind) {
    Query(sync_normal).Run();
    bool changed = false;
    try {
      Query q(statement);
      bind(q);
      q.Run();
      changed = Changed();
    } catch (...) {
      Query(sync_full).Run();
      throw;
    }
    Query(sync_full).Run();
    return changed;
  }

  bool JobExists(const std::string& id) {
    Query q(job_state);
    q.BindText(1, id);
    return q.Step();
  }

  // Before an artefact is written: a job owner must exist (kNotFound "jobId"), so that no job
  // artefact is written that retention could not find; a workpiece's files may come before its
  // record.
  void RequireArtefactOwner(const std::string& owner) {
    if (IsWorkpieceOwner(owner)) return;
    std::lock_guard guard(mu);
    if (!JobExists(owner)) throw Error(ErrorCode::kNotFound, "jobId", "no job " + Quoted(owner));
  }

  // After an UPDATE ... WHERE state IN (1, 2) changed nothing: says why.
  [[noreturn]] void ThrowNotChangeable(const std::string& id, const char* change) {
    Query q(job_state);
    q.BindText(1, id);
    if (!q.Step()) throw Error(ErrorCode::kNotFound, "jobId", "no job " + Quoted(id));
    const auto state = static_cast<JobState>(q.Int(0));
    throw Error(ErrorCode::kFailedPrecondition, "jobId",
                "job " + id + " is " + JobStateName(state) + "; only a queued or running job can " +
                    change);
  }

  bool Changed() const { return sqlite3_changes(db.get()) > 0; }

  // Cell references of a new job: absent (inline cell) or an existing (name, version).
  void CheckCellReference(const JobRecord& job) {
    if (job.cell_name.empty()) {
      if (job.cell_version != 0) {
        ThrowInvalid("cellVersion", "is " + std::to_string(job.cell_version) +
                                        " but cellName is empty (an inline cell has no version)");
      }
      return;
    }
    CheckCellName(job.cell_name);
    if (job.cell_version < 1) {
      ThrowInvalid("cellVersion", "is " + std::to_string(job.cell_version) +
                                      ", expected a stored version >= 1 (resolve 0, the latest, "
                                      "with GetCell before submitting)");
    }
    Query q(get_cell);
    q.BindText(1, job.cell_name).Bind(2, 0);
    if (!q.Step()) {
      throw Error(ErrorCode::kNotFound, "cellName", "no cell " + Quoted(job.cell_name));
    }
    const int64_t latest = q.Int(1);
    if (job.cell_version > latest) {
      throw Error(ErrorCode::kNotFound, "cellVersion",
                  "cell " + Quoted(job.cell_name) + " has no version " +
                      std::to_string(job.cell_version) + " (the latest is " +
                      std::to_string(latest) + ")");
    }
  }

  // The artefact folders the store owns: those of jobs, and with `workpieces` also those of
  // workpieces.
  std::vector<std::string> ArtefactFolders(bool workpieces) {
    std::vector<std::string> ids;
    std::error_code ec;
    for (std::filesystem::directory_iterator it(artefacts, ec), end; !ec && it != end;
         it.increment(ec)) {
      const std::string name = it->path().filename().string();
      // Only folders that look like ours; anything else in there is not the store's to touch.
      const bool ours = IsValidJobId(name) || (workpieces && IsWorkpieceOwner(name));
      std::error_code type_ec;
      if (ours && it->is_directory(type_ec)) ids.push_back(name);
    }
    if (ec) {
      throw Error(ErrorCode::kInternal, artefacts.string(), "cannot be listed: " + ec.message());
    }
    return ids;
  }

  // Temporaries are left only by a crash in WriteArtefact; nothing ever reads them.
  void RemoveTemporaries() {
    for (const std::string& id : ArtefactFolders(/*workpieces=*/true)) {
      std::error_code ec;
      const std::filesystem::path folder = artefacts / id;
      std::vector<std::filesystem::path> stale;
      for (std::filesystem::directory_iterator it(folder, ec), end; !ec && it != end;
           it.increment(ec)) {
        if (internal::IsTemporaryName(it->path().filename().string())) stale.push_back(it->path());
      }
      if (ec) {
        throw Error(ErrorCode::kInternal, folder.string(), "cannot be listed: " + ec.message());
      }
      for (const auto& path : stale) {
        if (!std::filesystem::remove(path, ec) && ec) {
          throw Error(ErrorCode::kInternal, path.string(), "cannot be removed: " + ec.message());
        }
      }
    }
  }
};

Store::Store(std::unique_ptr<Impl> impl) : impl_(std::move(impl)) {}
Store::~Store() = default;

std::unique_ptr<Store> Store::Open(const std::filesystem::path& dir, StoreOptions options) {
  CheckOptions(options);
  auto impl = std::make_unique<Impl>(dir, options);
  impl->RemoveTemporaries();
  return std::unique_ptr<Store>(new Store(std::move(impl)));
}

const std::filesystem::path& Store::dir() const { return impl_->dir; }
const std::filesystem::path& Store::db_path() const { return impl_->db_path; }

// --- Workpieces

bool Store::PutWorkpiece(const WorkpieceRecord& workpiece) {
  if (!IsSha256Hex(workpiece.id)) {
    ThrowInvalid("workpieceId",
                 Quoted(workpiece.id) + " is not a SHA-256: expected 64 lowercase hex digits");
  }
  const auto spec_size = static_cast<int64_t>(workpiece.spec.size());
  if (workpiece.size_bytes != 0 && workpiece.size_bytes < spec_size) {
    ThrowInvalid("sizeBytes", "is " + std::to_string(workpiece.size_bytes) +
                                  ", less than the spec's " + std::to_string(spec_size) + " bytes");
  }
  CheckNonNegative(workpiece.created_unix_ms, "createdUnixMs");
  const int64_t created = workpiece.created_unix_ms != 0 ? workpiece.created_unix_ms : NowUnixMs();
  const int64_t size = workpiece.size_bytes != 0 ? workpiece.size_bytes : spec_size;
  std::lock_guard lock(impl_->mu);
  Query q(impl_->put_workpiece);
  q.BindText(1, workpiece.id)
      .BindText(2, workpiece.name)
      .BindBlob(3, workpiece.spec)
      .Bind(4, size)
      .Bind(5, created);
  q.Run();
  return impl_->Changed();
}

std::optional<WorkpieceRecord> Store::GetWorkpiece(const std::string& id) {
  std::lock_guard lock(impl_->mu);
  Query q(impl_->get_workpiece);
  q.BindText(1, id);
  if (!q.Step()) return std::nullopt;
  return WorkpieceRecord{.id = q.Text(0),
                         .name = q.Text(1),
                         .spec = q.Blob(2),
                         .created_unix_ms = q.Int(4),
                         .size_bytes = q.Int(3)};
}

std::vector<WorkpieceRecord> Store::ListWorkpieces() {
  std::lock_guard lock(impl_->mu);
  Query q(impl_->list_workpieces);
  std::vector<WorkpieceRecord> out;
  while (q.Step()) {
    out.push_back(WorkpieceRecord{
        .id = q.Text(0), .name = q.Text(1), .created_unix_ms = q.Int(3), .size_bytes = q.Int(2)});
  }
  return out;
}

// --- Cells

CellRecord Store::PutCell(const std::string& name, const std::string& spec) {
  CheckCellName(name);
  std::lock_guard lock(impl_->mu);
  // One transaction: reading the latest and writing latest + 1 must not interleave with another
  // process's put (this process's are serialized by the mutex already).
  Transaction tx(impl_->db);
  int32_t latest = 0;
  {
    Query q(impl_->get_cell);
    q.BindText(1, name).Bind(2, 0);
    if (q.Step()) {
      latest = static_cast<int32_t>(q.Int(1));
      if (q.Blob(2) == spec) {
        return CellRecord{
            .name = q.Text(0), .version = latest, .spec = spec, .created_unix_ms = q.Int(3)};
      }
    }
  }
  CellRecord cell{
      .name = name, .version = latest + 1, .spec = spec, .created_unix_ms = NowUnixMs()};
  Query q(impl_->insert_cell);
  q.BindText(1, cell.name)
      .Bind(2, cell.version)
      .BindBlob(3, cell.spec)
      .Bind(4, cell.created_unix_ms);
  q.Run();
  tx.Commit();
  return cell;
}

std::optional<CellRecord> Store::GetCell(const std::string& name, int32_t version) {
  if (version < 0) ThrowInvalid("cellVersion", "is " + std::to_string(version) + ", expected >= 0");
  std::lock_guard lock(impl_->mu);
  Query q(impl_->get_cell);
  q.BindText(1, name).Bind(2, version);
  if (!q.Step()) return std::nullopt;
  return CellRecord{.name = q.Text(0),
                    .version = static_cast<int32_t>(q.Int(1)),
                    .spec = q.Blob(2),
                    .created_unix_ms = q.Int(3)};
}

std::vector<CellRecord> Store::ListCells() {
  std::lock_guard lock(impl_->mu);
  Query q(impl_->list_cells);
  std::vector<CellRecord> out;
  while (q.Step()) {
    out.push_back(CellRecord{
        .name = q.Text(0), .version = static_cast<int32_t>(q.Int(1)), .created_unix_ms = q.Int(2)});
  }
  return out;
}

std::vector<CellRecord> Store::ListCellVersions(const std::string& name) {
  std::lock_guard lock(impl_->mu);
  Query q(impl_->list_cell_versions);
  q.BindText(1, name);
  std::vector<CellRecord> out;
  while (q.Step()) {
    out.push_back(CellRecord{
        .name = q.Text(0), .version = static_cast<int32_t>(q.Int(1)), .created_unix_ms = q.Int(2)});
  }
  return out;
}

// --- Programs and jobs

JobRecord Store::CreateJob(JobRecord job, const std::string& program_bytes, bool* existing) {
  if (existing != nullptr) *existing = false;
  if (!job.id.empty()) CheckJobId(job.id);
  if (job.idempotency_key.size() > kMaxIdempotencyKeyBytes) {
    ThrowInvalid("idempotencyKey", "is " + std::to_string(job.idempotency_key.size()) +
                                       " bytes, expected at most " +
                                       std::to_string(kMaxIdempotencyKeyBytes));
  }
  if (!job.idempotency_key.empty() && job.request_sha256.empty()) {
    ThrowInvalid("requestSha256", "is empty; an idempotency key needs the request's hash");
  }
  const std::string program_sha256 = Sha256Hex(program_bytes);
  if (!job.program_sha256.empty() && job.program_sha256 != program_sha256) {
    ThrowInvalid("programSha256", "is " + Quoted(job.program_sha256) +
                                      " but the program's SHA-256 is " + program_sha256);
  }
  CheckNonNegative(job.created_unix_ms, "createdUnixMs");
  CheckNonNegative(job.points_total, "pointsTotal");

  const int64_t now = NowUnixMs();
  job.program_sha256 = program_sha256;
  job.state = JobState::kQueued;
  job.verdict = kVerdictNone;
  job.attempts = 0;
  job.points_done = 0;
  job.error_code.clear();
  job.error_message.clear();
  job.result.clear();
  if (job.created_unix_ms == 0) job.created_unix_ms = now;
  job.updated_unix_ms = now;
  job.finished_unix_ms = 0;
  job.cancel_requested = false;

  std::lock_guard lock(impl_->mu);
  Transaction tx(impl_->db);
  if (!job.idempotency_key.empty()) {
    Query q(impl_->job_by_key);
    q.BindText(1, job.idempotency_key);
    if (q.Step()) {
      const std::string id = q.Text(0);
      if (q.Text(1) != job.request_sha256) {
        throw Error(
            ErrorCode::kFailedPrecondition, "idempotencyKey",
            Quoted(job.idempotency_key) + " was used for a different request (job " + id + ")");
      }
      Query get(impl_->get_job);
      get.BindText(1, id);
      if (!get.Step()) throw Error(ErrorCode::kInternal, impl_->db_path.string(), "job vanished");
      if (existing != nullptr) *existing = true;
      return ReadJob(get, /*with_bytes=*/true);  // nothing written: the rollback is a no-op
    }
  }
  if (!job.workpiece_id.empty()) {
    Query q(impl_->workpiece_exists);
    q.BindText(1, job.workpiece_id);
    if (!q.Step()) {
      throw Error(ErrorCode::kNotFound, "workpieceId", "no workpiece " + Quoted(job.workpiece_id));
    }
  }
  impl_->CheckCellReference(job);
  if (job.id.empty()) {
    do {
      job.id = NewJobId();
    } while (impl_->JobExists(job.id));
  } else if (impl_->JobExists(job.id)) {
    throw Error(ErrorCode::kFailedPrecondition, "jobId", "job " + job.id + " exists already");
  }
  {
    Query q(impl_->insert_program);
    q.BindText(1, program_sha256).BindBlob(2, program_bytes).Bind(3, now);
    q.Run();
  }
  {
    Query q(impl_->insert_job);
    q.BindText(1, job.id)
        .BindTextOrNull(2, job.idempotency_key)
        .BindText(3, job.request_sha256)
        .BindTextOrNull(4, job.workpiece_id)
        .BindTextOrNull(5, job.cell_name);
    if (job.cell_name.empty()) {
      q.BindNull(6);
    } else {
      q.Bind(6, job.cell_version);
    }
    q.BindText(7, job.program_sha256)
        .BindText(8, job.program_name)
        .BindBlob(9, job.request)
        .Bind(10, job.points_total)
        .BindText(11, job.submitted_by)
        .Bind(12, job.created_unix_ms)
        .Bind(13, job.updated_unix_ms);
    q.Run();
  }
  {
    Query q(impl_->insert_job_plc);
    q.BindText(1, job.id).Bind(2, static_cast<int64_t>(job.plc_program));
    q.Run();
    const int64_t number = sqlite3_last_insert_rowid(impl_->db.get());
    job.plc_number = number <= UINT32_MAX ? static_cast<uint32_t>(number) : 0;
  }
  tx.Commit();  // synchronous=FULL: the WAL is on disk when this returns
  return job;
}

std::optional<std::string> Store::JobIdOfPlcNumber(uint32_t number) {
  std::lock_guard lock(impl_->mu);
  Query q(impl_->job_of_plc_number);
  q.Bind(1, static_cast<int64_t>(number));
  if (!q.Step()) return std::nullopt;
  return q.Text(0);
}

// --- PLC programs

namespace {

PlcProgramRecord ReadPlcProgram(const Query& q, bool with_request) {
  PlcProgramRecord p;
  p.number = static_cast<uint32_t>(q.Int(0));  // CHECK: 1 .. 2^32 - 1
  p.program_name = q.Text(1);
  p.program_sha256 = q.Text(2);
  p.workpiece_id = q.Text(3);
  p.cell_name = q.Text(4);
  p.cell_version = static_cast<int32_t>(q.Int(5));
  p.updated_unix_ms = q.Int(6);
  p.updated_by = q.Text(7);
  if (with_request) p.request = q.Blob(8);
  return p;
}

}  // namespace

PlcProgramRecord Store::PutPlcProgram(PlcProgramRecord program) {
  if (program.number == 0) ThrowInvalid("number", "is 0, expected 1 to 4294967295");
  if (program.cell_version < 0) {
    ThrowInvalid("cellVersion", "is " + std::to_string(program.cell_version) +
                                    ", expected 0 (the latest) or a stored version");
  }
  if (program.cell_name.empty() && program.cell_version != 0) {
    ThrowInvalid("cellVersion", "is " + std::to_string(program.cell_version) +
                                    " but cellName is empty (an inline cell has no version)");
  }
  CheckNonNegative(program.updated_unix_ms, "updatedUnixMs");
  if (program.updated_unix_ms == 0) program.updated_unix_ms = NowUnixMs();
  std::lock_guard lock(impl_->mu);
  Transaction tx(impl_->db);
  if (!program.workpiece_id.empty()) {
    Query q(impl_->workpiece_exists);
    q.BindText(1, program.workpiece_id);
    if (!q.Step()) {
      throw Error(ErrorCode::kNotFound, "workpieceId",
                  "no workpiece " + Quoted(program.workpiece_id));
    }
  }
  if (!program.cell_name.empty()) {
    CheckCellName(program.cell_name);
    Query q(impl_->get_cell);
    q.BindText(1, program.cell_name).Bind(2, program.cell_version);
    if (!q.Step()) {
      throw Error(
          ErrorCode::kNotFound, program.cell_version == 0 ? "cellName" : "cellVersion",
          "no cell " + Quoted(program.cell_name) +
              (program.cell_version == 0 ? std::string()
                                         : " at version " + std::to_string(program.cell_version)));
    }
  }
  Query q(impl_->put_plc_program);
  q.Bind(1, static_cast<int64_t>(program.number))
      .BindText(2, program.program_name)
      .BindText(3, program.program_sha256)
      .BindTextOrNull(4, program.workpiece_id)
      .BindTextOrNull(5, program.cell_name)
      .Bind(6, program.cell_version)
      .BindBlob(7, program.request)
      .Bind(8, program.updated_unix_ms)
      .BindText(9, program.updated_by);
  q.Run();
  tx.Commit();
  return program;
}

std::optional<PlcProgramRecord> Store::GetPlcProgram(uint32_t number) {
  std::lock_guard lock(impl_->mu);
  Query q(impl_->get_plc_program);
  q.Bind(1, static_cast<int64_t>(number));
  if (!q.Step()) return std::nullopt;
  return ReadPlcProgram(q, /*with_request=*/true);
}

std::vector<PlcProgramRecord> Store::ListPlcPrograms() {
  std::lock_guard lock(impl_->mu);
  Query q(impl_->list_plc_programs);
  std::vector<PlcProgramRecord> out;
  while (q.Step()) out.push_back(ReadPlcProgram(q, /*with_request=*/false));
  return out;
}

bool Store::DeletePlcProgram(uint32_t number) {
  std::lock_guard lock(impl_->mu);
  Query q(impl_->delete_plc_program);
  q.Bind(1, static_cast<int64_t>(number));
  q.Run();
  return impl_->Changed();
}

std::optional<std::string> Store::GetProgram(const std::string& sha256) {
  std::lock_guard lock(impl_->mu);
  Query q(impl_->get_program);
  q.BindText(1, sha256);
  if (!q.Step()) return std::nullopt;
  return q.Blob(0);
}

std::optional<JobRecord> Store::GetJob(const std::string& id) {
  std::lock_guard lock(impl_->mu);
  Query q(impl_->get_job);
  q.BindText(1, id);
  if (!q.Step()) return std::nullopt;
  return ReadJob(q, /*with_bytes=*/true);
}

void Store::SetJobRunning(const std::string& id) {
  std::lock_guard lock(impl_->mu);
  // Without fsync, as progress: if a power loss takes this commit, the job is still queued and
  // runs again (with its attempts one lower), which is what a lost "running" would lead to anyway.
  const bool changed = impl_->RunWithoutFsync(
      impl_->set_running, [&](Query& q) { q.BindText(1, id).Bind(2, NowUnixMs()); });
  if (!changed) impl_->ThrowNotChangeable(id, "start running");
}

bool Store::SetJobProgress(const std::string& id, int64_t done, int64_t total) {
  CheckNonNegative(done, "pointsDone");
  CheckNonNegative(total, "pointsTotal");
  if (done > total) {
    ThrowInvalid("pointsDone",
                 "is " + std::to_string(done) + ", more than pointsTotal " + std::to_string(total));
  }
  std::lock_guard lock(impl_->mu);
  // Progress goes without fsync: a lost update is recomputed when the job runs again.
  const bool changed = impl_->RunWithoutFsync(impl_->set_progress, [&](Query& q) {
    q.BindText(1, id).Bind(2, done).Bind(3, total).Bind(4, NowUnixMs());
  });
  if (!changed && !impl_->JobExists(id)) {
    throw Error(ErrorCode::kNotFound, "jobId", "no job " + Quoted(id));
  }
  return changed;
}

bool Store::RequestCancel(const std::string& id) {
  std::lock_guard lock(impl_->mu);
  {
    Query q(impl_->request_cancel);
    q.BindText(1, id).Bind(2, NowUnixMs());
    q.Run();
  }
  if (impl_->Changed()) return true;
  if (!impl_->JobExists(id)) throw Error(ErrorCode::kNotFound, "jobId", "no job " + Quoted(id));
  return false;
}

void Store::FinishJob(const std::string& id, JobState state, int32_t verdict,
                      const std::string& result, const std::string& error_code,
                      const std::string& error_message) {
  if (state != JobState::kSucceeded && state != JobState::kFailed &&
      state != JobState::kCancelled) {
    ThrowInvalid("state", std::string("is ") + JobStateName(state) +
                              ", expected SUCCEEDED, FAILED or CANCELLED");
  }
  if (verdict < kVerdictNone || verdict > kVerdictRejected) {
    ThrowInvalid("verdict", "is " + std::to_string(verdict) + ", expected 0, 1 or 2");
  }
  std::lock_guard lock(impl_->mu);
  {
    Query q(impl_->finish_job);
    q.BindText(1, id)
        .Bind(2, static_cast<int64_t>(state))
        .Bind(3, verdict)
        .BindBlob(4, result)
        .BindText(5, error_code)
        .BindText(6, error_message)
        .Bind(7, NowUnixMs());
    q.Run();
  }
  if (!impl_->Changed()) impl_->ThrowNotChangeable(id, "be finished");
}

void Store::RequeueJob(const std::string& id) {
  std::lock_guard lock(impl_->mu);
  {
    Query q(impl_->requeue_job);
    q.BindText(1, id).Bind(2, NowUnixMs());
    q.Run();
  }
  if (!impl_->Changed()) impl_->ThrowNotChangeable(id, "be requeued");
}

std::vector<JobRecord> Store::ListJobs(const JobFilter& filter, int page_size,
                                       const std::string& page_token,
                                       std::string* next_page_token) {
  if (page_size < 0 || page_size > kMaxPageSize) {
    ThrowInvalid("pageSize", "is " + std::to_string(page_size) + ", expected 0 (the default " +
                                 std::to_string(kDefaultPageSize) + ") to " +
                                 std::to_string(kMaxPageSize));
  }
  CheckFilter(filter);
  const int size = page_size == 0 ? kDefaultPageSize : page_size;
  std::optional<std::pair<int64_t, std::string>> after;
  if (!page_token.empty()) after = DecodePageToken(page_token);

  std::vector<JobRecord> out;
  bool more = false;
  {
    std::lock_guard lock(impl_->mu);
    Query q(impl_->list_jobs);
    BindFilter(q, filter);
    if (after) {
      q.Bind(7, after->first).BindText(8, after->second);
    } else {
      q.BindNull(7).BindNull(8);
    }
    q.Bind(9, size + 1);  // one more than the page says whether another page follows
    while (q.Step()) {
      if (static_cast<int>(out.size()) == size) {
        more = true;
        break;
      }
      out.push_back(ReadJob(q, /*with_bytes=*/false));
    }
  }
  if (next_page_token != nullptr) {
    *next_page_token = more ? EncodePageToken(out.back()) : std::string();
  }
  return out;
}

int64_t Store::CountJobs(const JobFilter& filter) {
  CheckFilter(filter);
  std::lock_guard lock(impl_->mu);
  Query q(impl_->count_jobs);
  BindFilter(q, filter);
  q.Step();  // an aggregate always has its one row
  return q.Int(0);
}

std::vector<JobRecord> Store::JobsToResume() {
  std::lock_guard lock(impl_->mu);
  Query q(impl_->jobs_to_resume);
  std::vector<JobRecord> out;
  while (q.Step()) out.push_back(ReadJob(q, /*with_bytes=*/true));
  return out;
}

// --- Audit

int64_t Store::AppendAudit(AuditRecord record) {
  CheckNonNegative(record.at_unix_ms, "atUnixMs");
  if (record.at_unix_ms == 0) record.at_unix_ms = NowUnixMs();
  std::lock_guard lock(impl_->mu);
  Query q(impl_->insert_audit);
  q.Bind(1, record.at_unix_ms)
      .BindText(2, record.who)
      .BindText(3, record.peer)
      .BindText(4, record.action)
      .BindText(5, record.job_id)
      .BindText(6, record.program_sha256)
      .BindText(7, record.outcome)
      .BindText(8, record.reason);
  q.Run();
  return sqlite3_last_insert_rowid(impl_->db.get());
}

std::vector<AuditRecord> Store::ListAudit(const std::string& job_id) {
  std::lock_guard lock(impl_->mu);
  Query q(impl_->list_audit);
  q.BindTextOrNull(1, job_id);
  std::vector<AuditRecord> out;
  while (q.Step()) {
    out.push_back(AuditRecord{.seq = q.Int(0),
                              .at_unix_ms = q.Int(1),
                              .who = q.Text(2),
                              .peer = q.Text(3),
                              .action = q.Text(4),
                              .job_id = q.Text(5),
                              .program_sha256 = q.Text(6),
                              .outcome = q.Text(7),
                              .reason = q.Text(8)});
  }
  return out;
}

// --- Artefacts

std::filesystem::path Store::ArtefactPath(const std::string& owner, const std::string& name) const {
  CheckArtefactOwner(owner);
  CheckArtefactName(name);
  return impl_->artefacts / owner / name;
}

std::filesystem::path Store::WriteArtefact(const std::string& owner, const std::string& name,
                                           std::string_view bytes) {
  const std::filesystem::path path = ArtefactPath(owner, name);
  impl_->RequireArtefactOwner(owner);
  // The file work runs unlocked: a large artefact's fsync must not stall every other call.
  internal::CreateDirectoryDurably(path.parent_path());
  internal::WriteFileDurably(path, bytes);
  return path;
}

void Store::WriteArtefacts(const std::string& owner,
                           const std::vector<std::pair<std::string, std::string_view>>& files) {
  if (files.empty()) return;
  for (const auto& f : files) ArtefactPath(owner, f.first);  // checks every name first
  impl_->RequireArtefactOwner(owner);
  internal::WriteFilesDurably(ArtefactPath(owner, files[0].first).parent_path(), files);
}

void Store::WriteArtefactAt(const std::string& owner, const std::string& name, uint64_t offset,
                            std::string_view bytes) {
  const std::filesystem::path path = ArtefactPath(owner, name);
  impl_->RequireArtefactOwner(owner);
  internal::CreateDirectoryDurably(path.parent_path());
  internal::WriteFileAtDurably(path, offset, bytes);
}

std::optional<std::string> Store::ReadArtefact(const std::string& owner, const std::string& name) {
  return internal::ReadWholeFile(ArtefactPath(owner, name));
}

// --- Retention

int64_t Store::Prune(int64_t now_unix_ms) {
  CheckNonNegative(now_unix_ms, "nowUnixMs");
  std::set<std::string> doomed;
  {
    std::lock_guard lock(impl_->mu);
    const StoreOptions options = impl_->options;
    Transaction tx(impl_->db);
    if (options.max_age_ms > 0) {
      Query q(impl_->finished_before);
      q.Bind(1, now_unix_ms - options.max_age_ms);  // both >= 0: no overflow
      while (q.Step()) doomed.insert(q.Text(0));
    }
    if (options.max_finished_jobs > 0) {
      Query q(impl_->finished_beyond);
      q.Bind(1, options.max_finished_jobs);
      while (q.Step()) doomed.insert(q.Text(0));
    }
    for (const std::string& id : doomed) {
      Query q(impl_->delete_job);
      q.BindText(1, id);
      q.Run();
    }
    if (!doomed.empty()) Query(impl_->delete_unused_programs).Run();
    tx.Commit();
  }
  // Files go after the commit: a crash in between leaves folders of jobs that no longer exist,
  // which the sweep below (on this call or the next) removes; the reverse order could leave jobs
  // whose artefacts are gone.
  for (const std::string& id : impl_->ArtefactFolders(/*workpieces=*/false)) {
    bool orphan = doomed.count(id) != 0;
    if (!orphan) {
      std::lock_guard lock(impl_->mu);
      orphan = !impl_->JobExists(id);
    }
    if (!orphan) continue;
    std::error_code ec;
    std::filesystem::remove_all(impl_->artefacts / id, ec);
    if (ec) {
      throw Error(ErrorCode::kInternal, (impl_->artefacts / id).string(),
                  "cannot be removed: " + ec.message());
    }
  }
  return static_cast<int64_t>(doomed.size());
}

void Store::set_options(StoreOptions options) {
  CheckOptions(options);
  std::lock_guard lock(impl_->mu);
  impl_->options = options;
}

StoreOptions Store::options() const {
  std::lock_guard lock(impl_->mu);
  return impl_->options;
}

#undef SURFGRIND_JOB_FILTER
#undef SURFGRIND_JOB_COLUMNS_WITH_BYTES
#undef SURFGRIND_JOB_COLUMNS

}  // namespace surfgrind::store
