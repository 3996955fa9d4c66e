// The daemon's jobs: validation at submission, the durable queue, the worker pool that runs the
// simulations, one-slot snapshots that watchers read, the surfel-model cache, and the final
// states that the error queries read. gRPC threads call in here; only the workers simulate.
#pragma once

#include <atomic>
#include <condition_variable>
#include <deque>
#include <functional>
#include <future>
#include <list>
#include <map>
#include <memory>
#include <mutex>
#include <string>
#include <thread>
#include <vector>

#include "surfgrind/service/simulate.h"
#include "surfgrind/sim/assess/assessment.h"
#include "surfgrind/sim/surfel/workpiece_model.h"
#include "surfgrind/store/store.h"
#include "surfgrind/v1/service.pb.h"

namespace surfgrind::daemon {

struct JobManagerOptions {
  int workers = 2;
  int queue_capacity = 64;
  int model_cache_size = 4;     // surfel models kept in memory (LRU)
  int finished_cache_size = 8;  // final states kept for the error queries (LRU)
  int max_program_points = 1'000'000;
  // A job found running at start (the daemon died during it) after this many attempts is not
  // run again but FAILED: a job that crashes the daemon must not do so forever.
  int max_attempts = 5;
};

// What the workers report, for the metrics (all optional).
struct JobObserver {
  std::function<void(double us_per_point, size_t points)> on_simulated;
  std::function<void(store::JobState from, store::JobState to)> on_state;
  std::function<void(bool cached)> on_model;  // a model was needed: cached or built
};

// A built surfel model and what the job format needs to refer to it.
struct CachedModel {
  std::shared_ptr<const sim::WorkpieceModel> model;
  size_t patch_count = 0;
  std::vector<std::string> patch_names;
};

// A finished job's predicted surface, for the error queries.
struct FinishedState {
  std::shared_ptr<const CachedModel> model;
  std::vector<float> d_mm;  // per surfel, the final displacement
  sim::ToleranceBand band;
  std::vector<uint8_t> toleranced;  // per patch
  // A uniform grid over the final displaced points, for nearest-surfel queries.
  double cell_mm = 1;
  Eigen::Vector3d origin;
  Eigen::Vector3i dims;
  std::vector<uint32_t> cell_start, ids;
  std::vector<Eigen::Vector3f> points;  // final displaced point per surfel (NaN if no stock)

  // The nearest surfel to p (by final position), or -1 if none has stock.
  int64_t Nearest(const Eigen::Vector3d& p, double* distance_mm) const;
};

class JobManager {
 public:
  JobManager(store::Store& store, JobManagerOptions options, JobObserver observer = {});
  ~JobManager();

  // Re-queues what was queued or running when the daemon last stopped, then starts the workers.
  void Start();
  // Stops taking submissions; running jobs stop at the next contact point and go back to the
  // queue (they run again on restart); joins the workers. Idempotent.
  void Shutdown();
  bool shutting_down() const { return shutting_down_; }

  struct Submitted {
    std::string job_id, program_sha256;
    bool existing = false;
    uint32_t plc_number = 0;  // the job's number for PLCs
  };
  // Validates (INVALID_ARGUMENT with field paths), resolves the workpiece and cell, stores the
  // job durably and queues it. RESOURCE_EXHAUSTED when the queue is full, UNAVAILABLE when
  // shutting down, NOT_FOUND for an unknown workpiece or cell. `plc_program`: the stored PLC
  // program it comes from (SubmitPlcProgram), 0 for none.
  Submitted Submit(const v1::SubmitProgramRequest& request, const std::string& who,
                   uint32_t plc_program = 0);

  // Stored programs for the cell PLC (PlcProgramService). Put checks the submission as Submit
  // does (errors name "submit.<field>") and stores it under `number` (replacing one there).
  v1::PlcProgram PutPlcProgram(uint32_t number, const v1::SubmitProgramRequest& submit,
                               const std::string& who);
  v1::PlcProgram GetPlcProgram(uint32_t number);  // NOT_FOUND "number"
  std::vector<v1::PlcProgram> ListPlcPrograms();  // without the submissions
  bool DeletePlcProgram(uint32_t number);
  // The PLC's Validate: submits stored program `number` as a new job (NOT_FOUND "number").
  Submitted SubmitPlcProgram(uint32_t number, const std::string& who);
  // The job a PLC names by number (NOT_FOUND "jobNumber").
  std::string JobIdOfPlcNumber(uint32_t number);

  // Stores an uploaded workpiece (content-addressed). `step` and `mesh` may be empty.
  struct CreatedWorkpiece {
    std::string id;
    bool existing = false;
  };
  CreatedWorkpiece CreateWorkpiece(const v1::WorkpieceHeader& header, const std::string& step,
                                   const std::string& mesh);
  v1::WorkpieceInfo WorkpieceInfo(const std::string& id);  // NOT_FOUND
  std::vector<v1::WorkpieceInfo> ListWorkpieces();

  v1::CellInfo PutCell(const std::string& name, const v1::Cell& cell);
  v1::CellInfo GetCell(const std::string& name, uint32_t version);  // NOT_FOUND
  std::vector<v1::CellInfo> ListCells();

  // The job's latest snapshot, and a counter that grows with every change (for watchers).
  v1::JobSnapshot Snapshot(const std::string& id, uint64_t* version = nullptr);  // NOT_FOUND
  // The change counter alone (cheap); 0 if the job is not live (finished jobs do not change).
  uint64_t Version(const std::string& id) const;
  v1::JobSnapshot Cancel(const std::string& id);  // idempotent
  v1::GetResultResponse Result(const std::string& id);
  v1::ListJobsResponse List(const v1::ListJobsRequest& request);

  // The final state of a finished job, loaded on first use and cached. FAILED_PRECONDITION
  // for a job without a result.
  std::shared_ptr<const FinishedState> Finished(const std::string& id);

  // The job's program (as stored, its SHA-256 is the job's program_sha256).
  v1::Program Program(const std::string& id);

  // The job's model and its program validated and densified against it (for live mode).
  struct Plan {
    std::shared_ptr<const CachedModel> model;
    service::PreparedSimulation prepared;
  };
  Plan PlanOf(const std::string& id);

  size_t queue_depth() const;
  int running() const { return running_; }
  const JobManagerOptions& options() const { return options_; }
  void set_queue_capacity(int capacity);

 private:
  struct Live;
  // Submit's checks and the job record they make, without storing the job.
  struct Resolved {
    store::JobRecord job;
    std::string program_bytes;
  };
  Resolved Resolve(const v1::SubmitProgramRequest& request, const std::string& who);
  static v1::PlcProgram PlcProgramOf(const store::PlcProgramRecord& r);
  void WorkerLoop();
  void Run(const std::string& id);
  std::shared_ptr<const CachedModel> Model(const std::string& workpiece_id);
  std::shared_ptr<Live> LiveOf(const std::string& id) const;
  void Publish(Live& live, const std::function<void(v1::JobSnapshot&)>& change);
  void Retire(const std::string& id);

  store::Store& store_;
  JobManagerOptions options_;
  JobObserver observer_;
  std::atomic<bool> shutting_down_{false};
  std::atomic<int> running_{0};

  mutable std::mutex mu_;  // guards queue_, live_, released_
  std::condition_variable queue_cv_;
  std::deque<std::string> queue_;
  int reserved_ = 0;  // queue places held by submissions being stored
  std::map<std::string, std::shared_ptr<Live>> live_;  // queued and running jobs
  std::vector<std::thread> workers_;

  std::mutex model_mu_;  // guards models_ (LRU, front = newest) and building_
  std::list<std::pair<std::string, std::shared_ptr<const CachedModel>>> models_;
  std::map<std::string, std::shared_future<std::shared_ptr<const CachedModel>>> building_;

  std::mutex finished_mu_;
  std::list<std::pair<std::string, std::shared_ptr<const FinishedState>>> finished_;
};

}  // namespace surfgrind::daemon
