// The daemon's live mode: one released job followed at a time. A thread reads the newest pose
// and force from the cell link's sources, maps the pose to a contact frame, steps the online
// simulation (live::LiveSimulation) and publishes the state for WatchCell.
//
// The as-ground record, artefacts of the job (docs/PROTOCOLS.md, "# Live mode"):
//   as_ground_d.f32  the predicted displacement d per surfel (mm, float32, host order: little
//                    endian here), in the model's surfel order: surfel count x 4 bytes
//   live.csv         a header line and one line per update
//   live.json        what the two hold: state "running" (a checkpoint) or "complete" (written by
//                    Stop), the run, the update count, the time, the byte sizes of the other two
// Crash safety: while it runs, a checkpoint of all three is written every
// `checkpoint_interval` (1 s) or `checkpoint_updates` (250) updates, whichever comes first, by a
// writer thread, so an update never waits for the disk (the loop hands over a copy of d and the
// new csv lines; a slow disk merges checkpoints, it never queues them). A checkpoint writes
// only live.csv's new lines, at the length the last live.json gave (Store::WriteArtefactAt:
// written, cut there, synced), then as_ground_d.f32 and live.json together (temporaries,
// renames with live.json last, a sync): its cost does not grow with the run's length. The
// run's first checkpoint writes all three whole. live.json's live_csv_bytes is the record:
// after a crash live.csv may hold a tail past it (lines written before the crash, their
// live.json not), which readers leave off and the next run's kept copy does not carry. Stop
// writes the rest with state "complete". After kill -9 the last checkpoint is there: at most
// ~1 s of the record (plus a checkpoint being written) is lost.
// Starting live mode again on a job that has a record keeps the old one as live-<run>.json,
// live-<run>.csv and as_ground_d-<run>.f32 before the new run writes its own.
//
// Faults: the source states are refreshed every 20 ms, also while no sample comes, so
// pose_source and force_source show a stale stream ("cannelloni: fault"); with `cell_link` they
// also show the link's own state (its bus, the cell's heartbeat), e.g. "cannelloni: monitoring
// (cell link fault: the cell reports a fault in its heartbeat)". A fault of either that lasts
// `link_alert_after`, after the first update and before the program's last planned point,
// raises a "link" alert (once per fault). The samples a gap lost (by sequence, or by time
// against the stream's own period, whichever is more) are handed to LiveSimulation::Feed, which
// spreads the gap's dwell along the path. Samples received before Start are not followed: they
// belong to no run.
#pragma once

#include <array>
#include <atomic>
#include <chrono>
#include <condition_variable>
#include <functional>
#include <memory>
#include <mutex>
#include <optional>
#include <string>
#include <thread>
#include <vector>

#include "daemon/job_manager.h"
#include "live/live_simulation.h"
#include "surfgrind/drivers/sources.h"
#include "surfgrind/v1/service.pb.h"

namespace surfgrind::daemon {

struct LiveRunnerOptions {
  // A checkpoint after this long or this many updates since the last one, whichever is first:
  // what kill -9 can cost. 1 s at 250 Hz is 250 updates; a checkpoint of a 100k-surfel model
  // and a minute of csv is ~2 MB, so writing one a second is far inside any disk's budget.
  std::chrono::milliseconds checkpoint_interval{1000};
  uint64_t checkpoint_updates = 250;
  // How often the source (and link) states are read: fast enough that a fault shows within a
  // heartbeat period, slow enough to cost nothing beside the updates.
  std::chrono::milliseconds source_refresh{20};
  // A "link" alert when a fault has lasted this long: a lost sample or two makes a 250 Hz
  // stream stale for a moment (the CAN link's pose timeout is 20 ms) and costs nothing, since the
  // next sample's dwell covers the gap; 100 ms is 1-2 mm of path at grinding feeds.
  std::chrono::milliseconds link_alert_after{100};
};

class LiveRunner {
 public:
  // The cell link's own state (its bus, the cell's heartbeat), beside the sources' freshness.
  using LinkStatusFn = std::function<drivers::LinkStatus()>;

  // The sources may be null (no cell link configured): Start is then FAILED_PRECONDITION.
  // `cell_link` may be empty (the state is then the sources' alone).
  LiveRunner(JobManager& jobs, store::Store& store, drivers::PoseSource* poses,
             drivers::ForceSource* forces, live::CellCalibration calibration,
             live::LiveBands bands = {}, LinkStatusFn cell_link = {},
             LiveRunnerOptions options = {});
  ~LiveRunner();

  v1::LiveState Start(const std::string& job_id);
  v1::LiveState Stop();  // idempotent
  // The latest state and a counter that grows with each change.
  v1::LiveState State(uint64_t* version = nullptr) const;
  uint64_t Version() const { return version_; }

  // Checkpoints written and failed since construction (a failure is logged; live mode goes on).
  uint64_t checkpoints_written() const { return checkpoints_written_; }
  uint64_t checkpoint_failures() const { return checkpoint_failures_; }

 private:
  // What the loop hands the writer: the prediction at `updates`, and the csv lines since the
  // last hand-over.
  struct Checkpoint {
    std::vector<float> d_mm;
    std::string lines;
    uint64_t updates = 0, samples_dropped = 0;
    double removed_volume_mm3 = 0;
    int64_t unix_ms = 0;
  };

  void Loop();
  void WriterLoop();
  // Loop thread: hands the current prediction and `pending_` to the writer.
  void HandOver();
  // Loop thread: reads the sources' and the link's states into state_; raises a "link" alert on
  // a new fault. Returns true if the state changed.
  bool RefreshSources();
  // Loop thread: the samples lost before this one (by sequence or by time, whichever is more);
  // learns the stream's period from the gap-free intervals.
  uint64_t MissedSamples(uint64_t dropped, double dt_s);
  // Writes the record: live.csv's new lines (csv_unwritten_) after its csv_durable_ bytes,
  // then as_ground_d.f32 and live.json together; the run's first record writes all three whole.
  void WriteRecord(const Checkpoint& c, bool complete);
  // Start: keeps an existing record of the job under numbered names; returns the new run.
  int KeepPreviousRecord(const std::string& job_id);

  JobManager& jobs_;
  store::Store& store_;
  drivers::PoseSource* poses_;
  drivers::ForceSource* forces_;
  live::CellCalibration calibration_;
  live::LiveBands bands_;
  LinkStatusFn cell_link_;
  LiveRunnerOptions options_;

  std::mutex run_mu_;  // Start/Stop
  std::thread thread_;
  std::atomic<bool> stop_{false};

  mutable std::mutex mu_;  // guards state_
  v1::LiveState state_;
  std::atomic<uint64_t> version_{1};

  // The run, set by Start before the threads start.
  std::string job_id_;
  int run_ = 0;
  int64_t started_unix_ms_ = 0;
  drivers::SampleClock::time_point started_;
  size_t planned_points_ = 0;

  // Owned by the loop thread while it runs (then by Stop).
  std::shared_ptr<const CachedModel> model_;
  std::unique_ptr<live::LiveSimulation> live_;
  std::string pending_;         // csv lines not handed over yet
  bool faulted_ = false;        // the sources or the link were in fault at the last refresh
  bool fault_alerted_ = false;  // this fault raised its alert
  bool fault_alerted_logged_ = false;
  drivers::SampleClock::time_point fault_since_{};
  // The stream's period: the median of the last gap-free intervals (s).
  static constexpr size_t kPeriodWindow = 15;
  std::array<double, kPeriodWindow> intervals_s_{};
  size_t interval_next_ = 0, interval_count_ = 0;
  double period_s_ = 0;
  std::optional<drivers::SampleClock::time_point> last_pose_received_;

  // The writer: the checkpoint waiting for it (merged when the writer is behind).
  std::mutex ckpt_mu_;
  std::condition_variable ckpt_cv_;
  std::optional<Checkpoint> ckpt_;
  bool writer_stop_ = false;
  std::thread writer_;
  // live.csv: the bytes a live.json vouches for, and the lines after them not yet written.
  // Owned by the writer while it runs (then by Stop).
  uint64_t csv_durable_ = 0;
  std::string csv_unwritten_;
  std::atomic<uint64_t> checkpoints_written_{0}, checkpoint_failures_{0};
};

}  // namespace surfgrind::daemon
