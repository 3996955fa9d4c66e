// The job store on a real SQLite database and real files, one fresh folder per test. What the
// store says is checked against what the test put in, against the SQLite C API reading the file
// behind the store's back, and against the file system.
#include <gtest/gtest.h>
#include <sqlite3.h>

#include <algorithm>
#include <atomic>
#include <fstream>
#include <set>
#include <thread>
#include <tuple>
#include <vector>

#include "store_test_util.h"
#include "surfgrind/store/sha256.h"
#include "surfgrind/store/store.h"

namespace surfgrind::store {
namespace {

using testing::ExpectError;
using testing::MakeJob;
using testing::Numbered;
using testing::Pattern;
using testing::TempDir;
namespace fs = std::filesystem;

// FIPS 180-2's digest of "abc", used as a program whose address the test knows independently.
constexpr const char* kAbcSha256 =
    "ba7816bf8f01cfea414140de5dae2223b00361a396177a9cb410ff61f20015ad";

class JobStore : public ::testing::Test {
 protected:
  Store& store() {
    if (!store_) store_ = Store::Open(dir_.path());
    return *store_;
  }
  fs::path db_path() const { return dir_.path() / "surfgrind.db"; }

  // Every file under the store folder whose name marks a temporary.
  std::vector<fs::path> Temporaries() const {
    std::vector<fs::path> out;
    for (const auto& entry : fs::recursive_directory_iterator(dir_.path() / "artefacts")) {
      const std::string name = entry.path().filename().string();
      if (name.find(".tmp.") != std::string::npos) out.push_back(entry.path());
    }
    return out;
  }

  TempDir dir_;
  std::unique_ptr<Store> store_;
};

// Runs one SQL statement on the file with the plain C API, outside the store.
std::string SqliteText(const fs::path& db, const char* sql) {
  sqlite3* handle = nullptr;
  EXPECT_EQ(
      sqlite3_open_v2(db.c_str(), &handle, SQLITE_OPEN_READWRITE | SQLITE_OPEN_CREATE, nullptr),
      SQLITE_OK);
  std::string value;
  char* error = nullptr;
  const int rc = sqlite3_exec(
      handle, sql,
      [](void* out, int, char** values, char**) {
        if (values[0] != nullptr) *static_cast<std::string*>(out) = values[0];
        return 0;
      },
      &value, &error);
  EXPECT_EQ(rc, SQLITE_OK) << (error != nullptr ? error : "");
  sqlite3_free(error);
  sqlite3_close(handle);
  return value;
}

// --- Workpieces and cells

TEST_F(JobStore, RoundTripsAWorkpieceAndStoresEachContentOnce) {
  const std::string spec("design\0stock", 12);
  WorkpieceRecord wp{.id = Sha256Hex(spec), .name = "plate", .spec = spec};
  EXPECT_TRUE(store().PutWorkpiece(wp));
  // The same content under another name is the same workpiece: nothing changes.
  WorkpieceRecord again = wp;
  again.name = "other name";
  EXPECT_FALSE(store().PutWorkpiece(again));

  const auto got = store().GetWorkpiece(wp.id);
  ASSERT_TRUE(got.has_value());
  EXPECT_EQ(got->id, wp.id);
  EXPECT_EQ(got->name, "plate");
  EXPECT_EQ(got->spec, spec);
  EXPECT_EQ(got->size_bytes, 12);
  EXPECT_GT(got->created_unix_ms, 0);
  EXPECT_FALSE(store().GetWorkpiece(Sha256Hex("unknown")).has_value());

  const auto list = store().ListWorkpieces();
  ASSERT_EQ(list.size(), 1u);
  EXPECT_EQ(list[0].id, wp.id);
  EXPECT_EQ(list[0].size_bytes, 12);
  EXPECT_TRUE(list[0].spec.empty());
}

TEST_F(JobStore, KeepsTheSizeOfAWorkpieceWithItsFiles) {
  // The daemon's workpieces are a spec plus files stored beside it: the size covers both.
  WorkpieceRecord wp{.id = Sha256Hex("content"), .name = "step part", .spec = "hdr"};
  wp.size_bytes = 1000003;
  EXPECT_TRUE(store().PutWorkpiece(wp));
  EXPECT_EQ(store().GetWorkpiece(wp.id)->size_bytes, 1000003);
  EXPECT_EQ(store().ListWorkpieces()[0].size_bytes, 1000003);
}

TEST_F(JobStore, RefusesAWorkpieceIdThatIsNotASha256) {
  for (const std::string id :
       {"", "abc", "ABA7816BF8F01CFEA414140DE5DAE2223B00361A396177A9CB410FF61F20015AD",
        "../ba7816bf8f01cfea414140de5dae2223b00361a396177a9cb410ff61f2001"}) {
    ExpectError(ErrorCode::kInvalidArgument, "workpieceId",
                [&] { store().PutWorkpiece({.id = id, .name = "x", .spec = "abc"}); });
  }
  const std::string msg = ExpectError(ErrorCode::kInvalidArgument, "sizeBytes", [&] {
    store().PutWorkpiece({.id = kAbcSha256, .name = "x", .spec = "abc", .size_bytes = 2});
  });
  EXPECT_NE(msg.find("3 bytes"), std::string::npos) << msg;
  EXPECT_TRUE(store().ListWorkpieces().empty());
}

TEST_F(JobStore, MakesANewCellVersionOnlyWhenTheSpecChanges) {
  EXPECT_EQ(store().PutCell("cell-1", "A").version, 1);
  EXPECT_EQ(store().PutCell("cell-1", "A").version, 1);
  EXPECT_EQ(store().PutCell("cell-1", "B").version, 2);
  // Only the latest version counts: going back to A is a change, so versions follow time.
  EXPECT_EQ(store().PutCell("cell-1", "A").version, 3);
  EXPECT_EQ(store().PutCell("other.cell", "Z").version, 1);

  const auto latest = store().GetCell("cell-1");
  ASSERT_TRUE(latest.has_value());
  EXPECT_EQ(latest->version, 3);
  EXPECT_EQ(latest->spec, "A");
  const auto v2 = store().GetCell("cell-1", 2);
  ASSERT_TRUE(v2.has_value());
  EXPECT_EQ(v2->spec, "B");
  EXPECT_FALSE(store().GetCell("cell-1", 4).has_value());
  EXPECT_FALSE(store().GetCell("nope").has_value());
  ExpectError(ErrorCode::kInvalidArgument, "cellVersion", [&] { store().GetCell("cell-1", -1); });

  const auto cells = store().ListCells();
  ASSERT_EQ(cells.size(), 2u);
  EXPECT_EQ(cells[0].name, "cell-1");
  EXPECT_EQ(cells[0].version, 3);
  EXPECT_EQ(cells[1].name, "other.cell");
  EXPECT_EQ(cells[1].version, 1);
  const auto versions = store().ListCellVersions("cell-1");
  ASSERT_EQ(versions.size(), 3u);
  for (int i = 0; i < 3; ++i) EXPECT_EQ(versions[i].version, i + 1);
}

TEST_F(JobStore, RefusesCellNamesOutsideTheApisAlphabet) {
  for (const std::string& name :
       std::vector<std::string>{"", "a/b", "a b", std::string(65, 'c'), std::string("a\0b", 3)}) {
    ExpectError(ErrorCode::kInvalidArgument, "cellName", [&] { store().PutCell(name, "spec"); });
  }
  EXPECT_TRUE(store().ListCells().empty());
}

// --- Jobs

TEST_F(JobStore, RoundTripsAJobAndStoresItsProgramByContent) {
  const std::string spec = "wp";
  ASSERT_TRUE(store().PutWorkpiece({.id = Sha256Hex(spec), .name = "w", .spec = spec}));
  const CellRecord cell = store().PutCell("cell", "settings");

  JobRecord job = MakeJob(std::string("resolved\0job", 12), 1000);
  job.idempotency_key = "key-1";
  job.workpiece_id = Sha256Hex(spec);
  job.cell_name = "cell";
  job.cell_version = cell.version;
  job.points_total = 77;
  // Fields that a new job starts afresh, whatever the caller sent.
  job.state = JobState::kSucceeded;
  job.attempts = 9;
  job.result = "stale";
  bool existing = true;
  const JobRecord created = store().CreateJob(job, "abc", &existing);
  EXPECT_FALSE(existing);
  EXPECT_EQ(created.id.size(), 18u);
  EXPECT_EQ(created.program_sha256, kAbcSha256);
  EXPECT_EQ(created.state, JobState::kQueued);

  const auto got = store().GetJob(created.id);
  ASSERT_TRUE(got.has_value());
  EXPECT_EQ(got->id, created.id);
  EXPECT_EQ(got->idempotency_key, "key-1");
  EXPECT_EQ(got->request_sha256, job.request_sha256);
  EXPECT_EQ(got->workpiece_id, Sha256Hex(spec));
  EXPECT_EQ(got->cell_name, "cell");
  EXPECT_EQ(got->cell_version, 1);
  EXPECT_EQ(got->program_sha256, kAbcSha256);
  EXPECT_EQ(got->program_name, "prog");
  EXPECT_EQ(got->request, std::string("resolved\0job", 12));
  EXPECT_EQ(got->state, JobState::kQueued);
  EXPECT_EQ(got->verdict, kVerdictNone);
  EXPECT_EQ(got->attempts, 0);
  EXPECT_EQ(got->points_done, 0);
  EXPECT_EQ(got->points_total, 77);
  EXPECT_EQ(got->result, "");
  EXPECT_EQ(got->submitted_by, "tester");
  EXPECT_EQ(got->created_unix_ms, 1000);
  EXPECT_GT(got->updated_unix_ms, 0);
  EXPECT_EQ(got->finished_unix_ms, 0);
  EXPECT_FALSE(got->cancel_requested);

  const auto program = store().GetProgram(kAbcSha256);
  ASSERT_TRUE(program.has_value());
  EXPECT_EQ(*program, "abc");
  EXPECT_FALSE(store().GetJob("j-0000000000000000").has_value());
  EXPECT_FALSE(store().GetProgram(Sha256Hex("")).has_value());
}

TEST_F(JobStore, WalksAJobThroughItsStates) {
  const std::string id = store().CreateJob(MakeJob("r"), "p").id;
  store().SetJobRunning(id);
  EXPECT_TRUE(store().SetJobProgress(id, 5, 10));
  auto job = store().GetJob(id);
  EXPECT_EQ(job->state, JobState::kRunning);
  EXPECT_EQ(job->attempts, 1);
  EXPECT_EQ(job->points_done, 5);
  EXPECT_EQ(job->points_total, 10);

  // Interrupted by a shutdown, then run again: a second attempt from the start.
  store().RequeueJob(id);
  job = store().GetJob(id);
  EXPECT_EQ(job->state, JobState::kQueued);
  EXPECT_EQ(job->points_done, 0);
  EXPECT_FALSE(store().SetJobProgress(id, 1, 10));  // not running: ignored
  store().SetJobRunning(id);
  EXPECT_EQ(store().GetJob(id)->attempts, 2);

  EXPECT_TRUE(store().RequestCancel(id));
  EXPECT_TRUE(store().GetJob(id)->cancel_requested);
  store().FinishJob(id, JobState::kCancelled, kVerdictNone, "partial", "", "");
  job = store().GetJob(id);
  EXPECT_EQ(job->state, JobState::kCancelled);
  EXPECT_EQ(job->result, "partial");
  EXPECT_GE(job->finished_unix_ms, job->created_unix_ms);

  // A finished job stays as it is.
  EXPECT_FALSE(store().RequestCancel(id));
  EXPECT_FALSE(store().SetJobProgress(id, 10, 10));
  std::string msg = ExpectError(ErrorCode::kFailedPrecondition, "jobId", [&] {
    store().FinishJob(id, JobState::kSucceeded, kVerdictPass, "", "", "");
  });
  EXPECT_NE(msg.find("CANCELLED"), std::string::npos) << msg;
  ExpectError(ErrorCode::kFailedPrecondition, "jobId", [&] { store().SetJobRunning(id); });
  ExpectError(ErrorCode::kFailedPrecondition, "jobId", [&] { store().RequeueJob(id); });
  EXPECT_EQ(store().GetJob(id)->result, "partial");
}

TEST_F(JobStore, RecordsAFailureWithItsCodeAndMessage) {
  const std::string id = store().CreateJob(MakeJob("r"), "p").id;
  store().SetJobRunning(id);
  store().FinishJob(id, JobState::kFailed, kVerdictNone, "", "INVALID_ARGUMENT", "bad knots");
  const auto job = store().GetJob(id);
  EXPECT_EQ(job->state, JobState::kFailed);
  EXPECT_EQ(job->error_code, "INVALID_ARGUMENT");
  EXPECT_EQ(job->error_message, "bad knots");
}

TEST_F(JobStore, NamesTheJobIdWhenTheJobIsUnknown) {
  const std::string id = "j-ffffffffffffffff";
  ExpectError(ErrorCode::kNotFound, "jobId", [&] { store().SetJobRunning(id); });
  ExpectError(ErrorCode::kNotFound, "jobId", [&] { store().SetJobProgress(id, 1, 2); });
  ExpectError(ErrorCode::kNotFound, "jobId", [&] { store().RequestCancel(id); });
  ExpectError(ErrorCode::kNotFound, "jobId",
              [&] { store().FinishJob(id, JobState::kSucceeded, kVerdictPass, "", "", ""); });
  ExpectError(ErrorCode::kNotFound, "jobId", [&] { store().RequeueJob(id); });
  ExpectError(ErrorCode::kNotFound, "jobId", [&] { store().WriteArtefact(id, "a.png", "x"); });
}

TEST_F(JobStore, RefusesBadStateChangesWithoutChangingTheJob) {
  const std::string id = store().CreateJob(MakeJob("r"), "p").id;
  ExpectError(ErrorCode::kInvalidArgument, "state",
              [&] { store().FinishJob(id, JobState::kRunning, kVerdictNone, "", "", ""); });
  ExpectError(ErrorCode::kInvalidArgument, "verdict",
              [&] { store().FinishJob(id, JobState::kSucceeded, 3, "", "", ""); });
  ExpectError(ErrorCode::kInvalidArgument, "pointsDone", [&] { store().SetJobProgress(id, 3, 2); });
  ExpectError(ErrorCode::kInvalidArgument, "pointsDone",
              [&] { store().SetJobProgress(id, -1, 2); });
  EXPECT_EQ(store().GetJob(id)->state, JobState::kQueued);
}

TEST_F(JobStore, ReturnsTheFirstJobForARepeatedIdempotencyKey) {
  JobRecord job = MakeJob("request");
  job.idempotency_key = "client-42";
  bool existing = true;
  const JobRecord first = store().CreateJob(job, "p", &existing);
  EXPECT_FALSE(existing);
  const JobRecord second = store().CreateJob(job, "p", &existing);
  EXPECT_TRUE(existing);
  EXPECT_EQ(second.id, first.id);
  EXPECT_EQ(second.request, "request");
  std::string token;
  EXPECT_EQ(store().ListJobs({}, 0, "", &token).size(), 1u);
}

TEST_F(JobStore, RefusesAnIdempotencyKeyReusedForAnotherRequest) {
  JobRecord job = MakeJob("request");
  job.idempotency_key = "client-42";
  const std::string id = store().CreateJob(job, "p").id;
  JobRecord other = MakeJob("another request");
  other.idempotency_key = "client-42";
  bool existing = true;
  const std::string msg = ExpectError(ErrorCode::kFailedPrecondition, "idempotencyKey",
                                      [&] { store().CreateJob(other, "p", &existing); });
  EXPECT_NE(msg.find("different request"), std::string::npos) << msg;
  EXPECT_NE(msg.find(id), std::string::npos) << msg;
  EXPECT_FALSE(existing);
  std::string token;
  EXPECT_EQ(store().ListJobs({}, 0, "", &token).size(), 1u);
}

TEST_F(JobStore, ChecksWhatANewJobRefersTo) {
  JobRecord job = MakeJob("r");
  job.workpiece_id = Sha256Hex("not stored");
  ExpectError(ErrorCode::kNotFound, "workpieceId", [&] { store().CreateJob(job, "p"); });

  store().PutCell("cell", "A");
  job = MakeJob("r");
  job.cell_name = "cell";
  job.cell_version = 2;
  const std::string msg =
      ExpectError(ErrorCode::kNotFound, "cellVersion", [&] { store().CreateJob(job, "p"); });
  EXPECT_NE(msg.find("latest is 1"), std::string::npos) << msg;
  job.cell_name = "absent";
  job.cell_version = 1;
  ExpectError(ErrorCode::kNotFound, "cellName", [&] { store().CreateJob(job, "p"); });
  job.cell_name = "";
  ExpectError(ErrorCode::kInvalidArgument, "cellVersion", [&] { store().CreateJob(job, "p"); });

  job = MakeJob("r");
  job.program_sha256 = Sha256Hex("another program");
  ExpectError(ErrorCode::kInvalidArgument, "programSha256", [&] { store().CreateJob(job, "p"); });
  job = MakeJob("r");
  job.id = "../etc";
  ExpectError(ErrorCode::kInvalidArgument, "jobId", [&] { store().CreateJob(job, "p"); });
  job = MakeJob("r");
  job.idempotency_key = "k";
  job.request_sha256 = "";
  ExpectError(ErrorCode::kInvalidArgument, "requestSha256", [&] { store().CreateJob(job, "p"); });
  job = MakeJob("r");
  job.idempotency_key = std::string(513, 'k');
  ExpectError(ErrorCode::kInvalidArgument, "idempotencyKey", [&] { store().CreateJob(job, "p"); });

  job = MakeJob("r");
  job.id = "j-given";
  store().CreateJob(job, "p");
  ExpectError(ErrorCode::kFailedPrecondition, "jobId", [&] { store().CreateJob(job, "p"); });
  std::string token;
  EXPECT_EQ(store().ListJobs({}, 0, "", &token).size(), 1u);
}

TEST_F(JobStore, PagesThroughJobsNewestFirstEachExactlyOnce) {
  // Creation times with ties, so the id must break them.
  std::vector<std::pair<int64_t, std::string>> expected;
  for (int i = 0; i < 25; ++i) {
    JobRecord job = MakeJob(Numbered("r", i), 1000 + 10 * (i / 3));
    job.id = Numbered("j-", 100 + (i * 7) % 25);
    store().CreateJob(job, "p");
    expected.emplace_back(job.created_unix_ms, job.id);
  }
  std::sort(expected.rbegin(), expected.rend());

  std::vector<std::pair<int64_t, std::string>> seen;
  std::vector<size_t> page_sizes;
  std::string token;
  do {
    const auto page = store().ListJobs({}, 10, token, &token);
    page_sizes.push_back(page.size());
    for (const auto& job : page) {
      seen.emplace_back(job.created_unix_ms, job.id);
      EXPECT_TRUE(job.request.empty());  // listings leave the bytes out
    }
  } while (!token.empty() && page_sizes.size() < 10);
  EXPECT_EQ(seen, expected);
  EXPECT_EQ(page_sizes, (std::vector<size_t>{10, 10, 5}));

  // A job created between pages, newer than all, does not shift the later pages.
  const auto first = store().ListJobs({}, 10, "", &token);
  store().CreateJob(MakeJob("late", 5000), "p");
  const auto second = store().ListJobs({}, 10, token, &token);
  ASSERT_EQ(second.size(), 10u);
  EXPECT_EQ(second[0].id, expected[10].second);

  ExpectError(ErrorCode::kInvalidArgument, "pageSize",
              [&] { store().ListJobs({}, 1001, "", &token); });
  ExpectError(ErrorCode::kInvalidArgument, "pageSize",
              [&] { store().ListJobs({}, -1, "", &token); });
  ExpectError(ErrorCode::kInvalidArgument, "pageToken",
              [&] { store().ListJobs({}, 10, "garbage", &token); });
  ExpectError(ErrorCode::kInvalidArgument, "pageToken",
              [&] { store().ListJobs({}, 10, "12.j/../x", &token); });
}

TEST_F(JobStore, FiltersJobsByStateReferencesAndCreationTime) {
  const std::string wp1 = Sha256Hex("w1"), wp2 = Sha256Hex("w2");
  store().PutWorkpiece({.id = wp1, .name = "1", .spec = "w1"});
  store().PutWorkpiece({.id = wp2, .name = "2", .spec = "w2"});
  store().PutCell("cell", "A");
  // Job i: created at 100 i, on workpiece 1 if i is even, in the cell if i % 3 == 0, program "q"
  // if i < 4, finished if i is odd.
  std::vector<std::string> ids;
  for (int i = 0; i < 10; ++i) {
    JobRecord job = MakeJob(Numbered("r", i), 100 * (i + 1));
    job.workpiece_id = i % 2 == 0 ? wp1 : wp2;
    if (i % 3 == 0) {
      job.cell_name = "cell";
      job.cell_version = 1;
    }
    ids.push_back(store().CreateJob(job, i < 4 ? "q" : "p").id);
    if (i % 2 == 1) store().FinishJob(ids.back(), JobState::kSucceeded, kVerdictPass, "", "", "");
  }
  const auto list = [&](const JobFilter& filter) {
    std::set<std::string> out;
    std::string token;
    for (const auto& job : store().ListJobs(filter, 0, "", &token)) out.insert(job.id);
    EXPECT_TRUE(token.empty());
    return out;
  };
  const auto pick = [&](const std::function<bool(int)>& keep) {
    std::set<std::string> out;
    for (int i = 0; i < 10; ++i) {
      if (keep(i)) out.insert(ids[i]);
    }
    return out;
  };
  EXPECT_EQ(list({.state = JobState::kSucceeded}), pick([](int i) { return i % 2 == 1; }));
  EXPECT_EQ(list({.state = JobState::kQueued}), pick([](int i) { return i % 2 == 0; }));
  EXPECT_EQ(list({.workpiece_id = wp1}), pick([](int i) { return i % 2 == 0; }));
  EXPECT_EQ(list({.cell_name = "cell"}), pick([](int i) { return i % 3 == 0; }));
  EXPECT_EQ(list({.program_sha256 = Sha256Hex("q")}), pick([](int i) { return i < 4; }));
  EXPECT_EQ(list({.since_unix_ms = 300, .until_unix_ms = 600}),
            pick([](int i) { return i >= 2 && i <= 4; }));
  EXPECT_EQ(list({.state = JobState::kSucceeded, .workpiece_id = wp2, .cell_name = "cell"}),
            pick([](int i) { return i == 3 || i == 9; }));
  EXPECT_TRUE(list({.workpiece_id = Sha256Hex("none")}).empty());
  // Counting applies the same filter.
  EXPECT_EQ(store().CountJobs({}), 10);
  EXPECT_EQ(store().CountJobs({.state = JobState::kSucceeded}), 5);
  EXPECT_EQ(store().CountJobs({.state = JobState::kQueued, .cell_name = "cell"}), 2);  // 0, 6
  EXPECT_EQ(store().CountJobs({.since_unix_ms = 300, .until_unix_ms = 600}), 3);
  std::string token;
  ExpectError(ErrorCode::kInvalidArgument, "untilUnixMs", [&] {
    store().ListJobs({.since_unix_ms = 500, .until_unix_ms = 500}, 0, "", &token);
  });
  ExpectError(ErrorCode::kInvalidArgument, "state",
              [&] { store().ListJobs({.state = static_cast<JobState>(7)}, 0, "", &token); });
}

TEST_F(JobStore, ResumesQueuedAndRunningJobsOldestFirstWithTheirRequests) {
  const std::string a = store().CreateJob(MakeJob("a", 300), "p").id;
  const std::string b = store().CreateJob(MakeJob("b", 100), "p").id;
  const std::string c = store().CreateJob(MakeJob("c", 200), "p").id;
  store().SetJobRunning(a);
  store().FinishJob(c, JobState::kSucceeded, kVerdictPass, "", "", "");
  const auto resume = store().JobsToResume();
  ASSERT_EQ(resume.size(), 2u);
  EXPECT_EQ(resume[0].id, b);
  EXPECT_EQ(resume[0].request, "b");
  EXPECT_EQ(resume[1].id, a);
  EXPECT_EQ(resume[1].state, JobState::kRunning);
}

// --- Audit

TEST_F(JobStore, AppendsAuditRecordsInOrderAndListsThemByJob) {
  const int64_t s1 = store().AppendAudit({.who = "op",
                                          .peer = "ipv4:127.0.0.1:5000",
                                          .action = "release",
                                          .job_id = "j-1",
                                          .program_sha256 = kAbcSha256,
                                          .outcome = "released"});
  const int64_t s2 = store().AppendAudit({.at_unix_ms = 42,
                                          .who = "op",
                                          .action = "release",
                                          .job_id = "j-2",
                                          .outcome = "refused",
                                          .reason = "verdict REJECTED"});
  const int64_t s3 = store().AppendAudit(
      {.who = "ctl", .action = "release", .job_id = "j-1", .outcome = "refused"});
  EXPECT_LT(s1, s2);
  EXPECT_LT(s2, s3);
  const auto all = store().ListAudit();
  ASSERT_EQ(all.size(), 3u);
  EXPECT_EQ(all[0].seq, s1);
  EXPECT_EQ(all[0].peer, "ipv4:127.0.0.1:5000");
  EXPECT_EQ(all[0].program_sha256, kAbcSha256);
  EXPECT_GT(all[0].at_unix_ms, 0);
  EXPECT_EQ(all[1].at_unix_ms, 42);
  EXPECT_EQ(all[1].reason, "verdict REJECTED");
  const auto j1 = store().ListAudit("j-1");
  ASSERT_EQ(j1.size(), 2u);
  EXPECT_EQ(j1[0].seq, s1);
  EXPECT_EQ(j1[1].seq, s3);
  EXPECT_EQ(j1[1].who, "ctl");
}

// --- The database file

TEST_F(JobStore, KeepsTheDatabaseInWriteAheadLogMode) {
  store().CreateJob(MakeJob("r"), "p");
  // Asked of SQLite on a connection of its own: the journal mode is a property of the file.
  EXPECT_EQ(SqliteText(db_path(), "PRAGMA journal_mode"), "wal");
  EXPECT_EQ(SqliteText(db_path(), "PRAGMA user_version"), "2");
  EXPECT_EQ(SqliteText(db_path(), "SELECT count(*) FROM jobs"), "1");
}

TEST_F(JobStore, RefusesAFileThatIsNotADatabaseAndLeavesItUntouched) {
  const std::string garbage = Pattern(8192, 1);
  { std::ofstream(db_path(), std::ios::binary) << garbage; }
  const std::string msg =
      ExpectError(ErrorCode::kInternal, db_path().string(), [&] { Store::Open(dir_.path()); });
  EXPECT_NE(msg.find("not a database"), std::string::npos) << msg;
  std::ifstream in(db_path(), std::ios::binary);
  const std::string after((std::istreambuf_iterator<char>(in)), std::istreambuf_iterator<char>());
  EXPECT_EQ(after, garbage);
}

TEST_F(JobStore, RefusesASqliteDatabaseThatIsNotAStore) {
  SqliteText(db_path(), "CREATE TABLE jobs (x)");
  ExpectError(ErrorCode::kFailedPrecondition, db_path().string(),
              [&] { Store::Open(dir_.path()); });
  EXPECT_EQ(SqliteText(db_path(), "SELECT count(*) FROM sqlite_master"), "1");
}

TEST_F(JobStore, RefusesAStoreWrittenWithANewerSchema) {
  store().CreateJob(MakeJob("r"), "p");
  store_.reset();
  SqliteText(db_path(), "PRAGMA user_version = 3");
  const std::string msg = ExpectError(ErrorCode::kFailedPrecondition, db_path().string(),
                                      [&] { Store::Open(dir_.path()); });
  EXPECT_NE(msg.find("version 3"), std::string::npos) << msg;
  EXPECT_EQ(SqliteText(db_path(), "SELECT count(*) FROM jobs"), "1");
}

TEST_F(JobStore, RefusesAStoreDirectoryThatIsAFile) {
  const fs::path file = dir_.path() / "plain-file";
  std::ofstream(file) << "x";
  ExpectError(ErrorCode::kInternal, file.string(), [&] { Store::Open(file); });
}

TEST_F(JobStore, AllowsOneOpenStorePerDirectory) {
  const std::string id = store().CreateJob(MakeJob("r"), "p").id;
  ExpectError(ErrorCode::kFailedPrecondition, (dir_.path() / "surfgrind.lock").string(),
              [&] { Store::Open(dir_.path()); });
  store_.reset();
  EXPECT_TRUE(store().GetJob(id).has_value());  // the lock went with the first store
}

TEST_F(JobStore, RefusesNegativeRetentionLimits) {
  ExpectError(ErrorCode::kInvalidArgument, "maxFinishedJobs",
              [&] { Store::Open(dir_.path(), {.max_finished_jobs = -1}); });
  ExpectError(ErrorCode::kInvalidArgument, "maxAgeMs",
              [&] { store().set_options({.max_age_ms = -5}); });
  EXPECT_EQ(store().options().max_age_ms, 0);
}

// --- Artefacts

TEST_F(JobStore, WritesArtefactsAtomicallyBesideTheDatabase) {
  const std::string id = store().CreateJob(MakeJob("r"), "p").id;
  const std::string bytes = Pattern(300000, 2);
  const fs::path path = store().WriteArtefact(id, "surfels.ply", bytes);
  EXPECT_EQ(path, dir_.path() / "artefacts" / id / "surfels.ply");
  EXPECT_EQ(store().ArtefactPath(id, "surfels.ply"), path);
  EXPECT_EQ(fs::file_size(path), bytes.size());
  EXPECT_EQ(store().ReadArtefact(id, "surfels.ply"), bytes);
  // Rewriting replaces the whole file.
  store().WriteArtefact(id, "surfels.ply", "short");
  EXPECT_EQ(store().ReadArtefact(id, "surfels.ply"), "short");
  store().WriteArtefact(id, "empty", "");
  EXPECT_EQ(store().ReadArtefact(id, "empty"), "");
  EXPECT_FALSE(store().ReadArtefact(id, "absent.png").has_value());
  EXPECT_TRUE(Temporaries().empty());
}

// The live record's live.csv grows by appending at the length its live.json gave: the bytes
// go at the offset, anything past them is cut, and a file shorter than the offset is refused
// (the record it continues is gone), never padded with a hole.
TEST_F(JobStore, WritesAnArtefactAtAnOffsetCuttingWhatLiesPastIt) {
  const std::string id = store().CreateJob(MakeJob("r"), "p").id;
  store().WriteArtefactAt(id, "live.csv", 0, "header\n");  // a new file, in a new folder
  EXPECT_EQ(store().ReadArtefact(id, "live.csv"), "header\n");
  store().WriteArtefactAt(id, "live.csv", 7, "1,a\n");
  EXPECT_EQ(store().ReadArtefact(id, "live.csv"), "header\n1,a\n");
  {
    std::ofstream torn(store().ArtefactPath(id, "live.csv"), std::ios::app | std::ios::binary);
    torn << "2,to";  // an interrupted write
  }
  store().WriteArtefactAt(id, "live.csv", 11, "2,b\n3,c\n");
  EXPECT_EQ(store().ReadArtefact(id, "live.csv"), "header\n1,a\n2,b\n3,c\n");
  store().WriteArtefactAt(id, "live.csv", 11, "");  // back to a shorter record
  EXPECT_EQ(store().ReadArtefact(id, "live.csv"), "header\n1,a\n");
  ExpectError(ErrorCode::kFailedPrecondition, store().ArtefactPath(id, "live.csv").string(),
              [&] { store().WriteArtefactAt(id, "live.csv", 40, "x"); });
  EXPECT_EQ(store().ReadArtefact(id, "live.csv"), "header\n1,a\n");
  ExpectError(ErrorCode::kNotFound, "jobId",
              [&] { store().WriteArtefactAt("no-such-job", "live.csv", 0, "x"); });
  ExpectError(ErrorCode::kInvalidArgument, "artefactName",
              [&] { store().WriteArtefactAt(id, "../x", 0, "x"); });
  EXPECT_TRUE(Temporaries().empty());
}

TEST_F(JobStore, RefusesArtefactNamesThatCouldLeaveTheJobsFolder) {
  const std::string id = store().CreateJob(MakeJob("r"), "p").id;
  for (const std::string& name : std::vector<std::string>{
           "../x", "a/b", "", "..", ".", ".hidden", "/etc/passwd", "a\nb", std::string(201, 'n')}) {
    SCOPED_TRACE(name);
    ExpectError(ErrorCode::kInvalidArgument, "artefactName",
                [&] { store().WriteArtefact(id, name, "x"); });
    ExpectError(ErrorCode::kInvalidArgument, "artefactName",
                [&] { store().ReadArtefact(id, name); });
  }
  for (const std::string job : {"..", "../x", "", "a/b"}) {
    ExpectError(ErrorCode::kInvalidArgument, "jobId", [&] { store().ArtefactPath(job, "a"); });
  }
  // Nothing was written anywhere, inside the store or beside it.
  EXPECT_FALSE(fs::exists(dir_.path() / "x"));
  EXPECT_FALSE(fs::exists(dir_.path() / "artefacts" / id));
}

TEST_F(JobStore, RemovesTemporariesACrashLeftWhenItOpens) {
  const std::string id = store().CreateJob(MakeJob("r"), "p").id;
  store().WriteArtefact(id, "result.pb", "kept");
  store_.reset();
  // What a writer killed between open and rename leaves (the form files.h documents).
  const fs::path stale = dir_.path() / "artefacts" / id / ".result.pb.tmp.0123456789abcdef";
  std::ofstream(stale) << "half";
  ASSERT_TRUE(fs::exists(stale));
  EXPECT_EQ(store().ReadArtefact(id, "result.pb"), "kept");
  EXPECT_FALSE(fs::exists(stale));
}

TEST_F(JobStore, KeepsAWorkpiecesFilesWrittenBeforeItsRecordOutOfJobRetention) {
  const std::string id = Sha256Hex("uploaded content");
  const std::string owner = WorkpieceArtefactOwner(id);
  EXPECT_EQ(owner, "workpiece-" + id);
  // Files first, then the record, so a record never names missing files.
  const fs::path step = store().WriteArtefact(owner, "design.step", Pattern(5000, 3));
  EXPECT_EQ(step, dir_.path() / "artefacts" / owner / "design.step");
  ASSERT_TRUE(store().PutWorkpiece({.id = id, .name = "part", .spec = "hdr"}));

  const std::string job = store().CreateJob(MakeJob("r"), "p").id;
  store().FinishJob(job, JobState::kSucceeded, kVerdictPass, "", "", "");
  store().set_options({.max_finished_jobs = 0, .max_age_ms = 1});
  EXPECT_EQ(store().Prune(store().GetJob(job)->finished_unix_ms + 2), 1);
  EXPECT_EQ(store().ReadArtefact(owner, "design.step"), Pattern(5000, 3));

  // Not a SHA-256 after the prefix: an ordinary (here unknown) job id, not a workpiece.
  ExpectError(ErrorCode::kNotFound, "jobId",
              [&] { store().WriteArtefact("workpiece-xyz", "design.step", "x"); });
}

// --- Retention

TEST_F(JobStore, PrunesTheOldestFinishedJobsBeyondTheLimit) {
  // Eight jobs; the first six finish in order of creation, each with its own program and an
  // artefact; one stays running and one queued (both older than all finished ones).
  const std::string running = store().CreateJob(MakeJob("running", 10), "shared").id;
  const std::string queued = store().CreateJob(MakeJob("queued", 20), "shared").id;
  store().SetJobRunning(running);
  std::vector<std::string> finished;
  for (int i = 0; i < 6; ++i) {
    const std::string id =
        store().CreateJob(MakeJob(Numbered("f", i), 100 + i), Numbered("prog", i)).id;
    store().WriteArtefact(id, "result.pb", "r");
    store().FinishJob(id, JobState::kSucceeded, kVerdictPass, "r", "", "");
    store().AppendAudit({.action = "release", .job_id = id, .outcome = "released"});
    finished.push_back(id);
  }
  store().set_options({.max_finished_jobs = 3});
  EXPECT_EQ(store().Prune(0), 3);

  for (int i = 0; i < 6; ++i) {
    SCOPED_TRACE(i);
    const bool kept = i >= 3;
    EXPECT_EQ(store().GetJob(finished[i]).has_value(), kept);
    EXPECT_EQ(fs::exists(dir_.path() / "artefacts" / finished[i]), kept);
    EXPECT_EQ(store().GetProgram(Sha256Hex(Numbered("prog", i))).has_value(), kept);
  }
  EXPECT_EQ(store().GetJob(running)->state, JobState::kRunning);
  EXPECT_EQ(store().GetJob(queued)->state, JobState::kQueued);
  EXPECT_TRUE(store().GetProgram(Sha256Hex("shared")).has_value());
  EXPECT_EQ(store().ListAudit().size(), 6u);  // the audit trail outlives the jobs
  EXPECT_EQ(store().Prune(0), 0);             // already within the limit
}

TEST_F(JobStore, PrunesFinishedJobsOlderThanTheMaxAge) {
  const std::string queued = store().CreateJob(MakeJob("q", 1), "p").id;
  const std::string done = store().CreateJob(MakeJob("d", 2), "p").id;
  store().FinishJob(done, JobState::kFailed, kVerdictNone, "", "INTERNAL", "x");
  const int64_t finished_at = store().GetJob(done)->finished_unix_ms;
  store().set_options({.max_age_ms = 1000});
  EXPECT_EQ(store().Prune(finished_at + 1000), 0);  // exactly the max age: not older
  EXPECT_TRUE(store().GetJob(done).has_value());
  EXPECT_EQ(store().Prune(finished_at + 1001), 1);
  EXPECT_FALSE(store().GetJob(done).has_value());
  // However old, a queued job is never pruned.
  EXPECT_EQ(store().Prune(finished_at + 1000000000), 0);
  EXPECT_TRUE(store().GetJob(queued).has_value());
  EXPECT_TRUE(store().GetProgram(Sha256Hex("p")).has_value());
}

TEST_F(JobStore, PruneRemovesArtefactFoldersOfJobsThatNoLongerExist) {
  const std::string id = store().CreateJob(MakeJob("r"), "p").id;
  store().WriteArtefact(id, "a", "x");
  // A folder left by a crash between an earlier Prune's commit and its file removal.
  fs::create_directories(dir_.path() / "artefacts" / "j-gone");
  std::ofstream(dir_.path() / "artefacts" / "j-gone" / "a") << "x";
  EXPECT_EQ(store().Prune(0), 0);
  EXPECT_FALSE(fs::exists(dir_.path() / "artefacts" / "j-gone"));
  EXPECT_EQ(store().ReadArtefact(id, "a"), "x");
}

// --- Threads

TEST_F(JobStore, KeepsEveryJobFromConcurrentWriters) {
  constexpr int kWriters = 4, kJobsEach = 50;
  Store& s = store();
  std::vector<std::vector<std::string>> ids(kWriters);
  std::atomic<int> writers_done{0};
  std::atomic<bool> reader_failed{false};
  std::vector<std::thread> threads;
  for (int w = 0; w < kWriters; ++w) {
    threads.emplace_back([&, w] {
      for (int i = 0; i < kJobsEach; ++i) {
        JobRecord job = MakeJob(Numbered(Numbered("w", w) + "-", i));
        job.idempotency_key = Numbered(Numbered("key-", w) + "-", i);
        ids[w].push_back(s.CreateJob(job, Numbered("program ", w)).id);
      }
      ++writers_done;
    });
  }
  threads.emplace_back([&] {
    // Lists while the writers write: every listing must be a consistent set of distinct jobs.
    int listings = 0;
    while (writers_done.load() < kWriters || listings == 0) {
      std::set<std::string> seen;
      std::string token;
      do {
        for (const auto& job : s.ListJobs({}, 37, token, &token)) {
          if (!seen.insert(job.id).second) reader_failed = true;
        }
      } while (!token.empty());
      ++listings;
    }
  });
  for (auto& t : threads) t.join();
  EXPECT_FALSE(reader_failed.load());

  std::set<std::string> all;
  for (const auto& list : ids) all.insert(list.begin(), list.end());
  EXPECT_EQ(all.size(), static_cast<size_t>(kWriters * kJobsEach));
  std::set<std::string> listed;
  std::string token;
  do {
    for (const auto& job : s.ListJobs({}, kMaxPageSize, token, &token)) listed.insert(job.id);
  } while (!token.empty());
  EXPECT_EQ(listed, all);
}

// --- What the cell PLC needs: job numbers and stored programs

TEST_F(JobStore, NumbersJobsInCreationOrderAndFindsThemByNumber) {
  const JobRecord a = store().CreateJob(MakeJob("a", 100), "p");
  JobRecord b_in = MakeJob("b", 200);
  b_in.plc_program = 7;
  const JobRecord b = store().CreateJob(b_in, "p");
  EXPECT_EQ(a.plc_number, 1u);
  EXPECT_EQ(b.plc_number, 2u);
  EXPECT_EQ(store().GetJob(b.id)->plc_number, 2u);
  EXPECT_EQ(store().GetJob(b.id)->plc_program, 7u);
  EXPECT_EQ(store().GetJob(a.id)->plc_program, 0u);
  EXPECT_EQ(store().JobIdOfPlcNumber(1), a.id);
  EXPECT_EQ(store().JobIdOfPlcNumber(2), b.id);
  EXPECT_FALSE(store().JobIdOfPlcNumber(3).has_value());
  std::string next;
  const auto listed = store().ListJobs({}, 0, "", &next);
  ASSERT_EQ(listed.size(), 2u);
  EXPECT_EQ(listed[0].plc_number, 2u);  // newest first
}

TEST_F(JobStore, NeverReusesAJobNumberOfAPrunedJob) {
  const JobRecord a = store().CreateJob(MakeJob("a"), "p");
  store().FinishJob(a.id, JobState::kSucceeded, kVerdictPass, "r", "", "");
  store().set_options({.max_finished_jobs = 1});
  const JobRecord b = store().CreateJob(MakeJob("b"), "p");
  store().FinishJob(b.id, JobState::kSucceeded, kVerdictPass, "r", "", "");
  ASSERT_EQ(store().Prune(0), 1);  // a goes
  EXPECT_FALSE(store().JobIdOfPlcNumber(a.plc_number).has_value());
  const JobRecord c = store().CreateJob(MakeJob("c"), "p");
  EXPECT_EQ(c.plc_number, 3u);  // not 1 again: a PLC holding 1 must not reach c
  EXPECT_EQ(SqliteText(db_path(), "SELECT count(*) FROM job_plc"), "2");
}

TEST_F(JobStore, MigratesAVersion1StoreNumberingItsJobsInCreationOrder) {
  const std::string later = store().CreateJob(MakeJob("later", 200), "p").id;
  const std::string earlier = store().CreateJob(MakeJob("earlier", 100), "p").id;
  store_.reset();
  // What a version 1 store is: the same tables without the PLC ones.
  SqliteText(db_path(), "DROP TABLE job_plc; DROP TABLE plc_programs; PRAGMA user_version = 1");
  store_ = Store::Open(dir_.path());
  EXPECT_EQ(SqliteText(db_path(), "PRAGMA user_version"), "2");
  EXPECT_EQ(store().GetJob(earlier)->plc_number, 1u);
  EXPECT_EQ(store().GetJob(later)->plc_number, 2u);
  EXPECT_EQ(store().CreateJob(MakeJob("new"), "p").plc_number, 3u);
}

TEST_F(JobStore, StoresReplacesListsAndDeletesPlcPrograms) {
  PlcProgramRecord p;
  p.number = 12;
  p.program_name = "faucet-side";
  p.program_sha256 = Sha256Hex("program");
  p.request = std::string("req\0uest", 8);
  p.updated_by = "operator";
  const PlcProgramRecord stored = store().PutPlcProgram(p);
  EXPECT_GT(stored.updated_unix_ms, 0);
  auto got = store().GetPlcProgram(12);
  ASSERT_TRUE(got.has_value());
  EXPECT_EQ(got->request, p.request);
  EXPECT_EQ(got->program_name, "faucet-side");
  EXPECT_TRUE(got->workpiece_id.empty());
  p.program_name = "faucet-side-v2";
  p.request = "other";
  store().PutPlcProgram(p);
  EXPECT_EQ(store().GetPlcProgram(12)->request, "other");
  p.number = 3;
  store().PutPlcProgram(p);
  const auto all = store().ListPlcPrograms();
  ASSERT_EQ(all.size(), 2u);
  EXPECT_EQ(all[0].number, 3u);
  EXPECT_EQ(all[1].number, 12u);
  EXPECT_TRUE(all[1].request.empty());  // listings leave the bytes out
  EXPECT_EQ(all[1].program_name, "faucet-side-v2");
  EXPECT_TRUE(store().DeletePlcProgram(12));
  EXPECT_FALSE(store().DeletePlcProgram(12));
  EXPECT_FALSE(store().GetPlcProgram(12).has_value());
}

TEST_F(JobStore, ChecksWhatAPlcProgramRefersTo) {
  PlcProgramRecord p;
  p.number = 0;
  ExpectError(ErrorCode::kInvalidArgument, "number", [&] { store().PutPlcProgram(p); });
  p.number = 1;
  p.workpiece_id = std::string(64, 'a');
  ExpectError(ErrorCode::kNotFound, "workpieceId", [&] { store().PutPlcProgram(p); });
  p.workpiece_id.clear();
  p.cell_name = "cell-a";
  ExpectError(ErrorCode::kNotFound, "cellName", [&] { store().PutPlcProgram(p); });
  store().PutCell("cell-a", "spec");
  p.cell_version = 2;
  ExpectError(ErrorCode::kNotFound, "cellVersion", [&] { store().PutPlcProgram(p); });
  p.cell_version = 0;
  EXPECT_EQ(store().PutPlcProgram(p).cell_name, "cell-a");
  EXPECT_EQ(store().ListPlcPrograms().size(), 1u);  // only the last one was stored
}

TEST(NewJobId, IsJAndSixteenHexDigitsAndDiffersEachTime) {
  std::set<std::string> ids;
  for (int i = 0; i < 100; ++i) {
    const std::string id = NewJobId();
    ASSERT_EQ(id.size(), 18u) << id;
    EXPECT_EQ(id.substr(0, 2), "j-");
    EXPECT_EQ(id.find_first_not_of("0123456789abcdef", 2), std::string::npos) << id;
    ids.insert(id);
  }
  EXPECT_EQ(ids.size(), 100u);
}

}  // namespace
}  // namespace surfgrind::store
