// Live mode's runner on its own: a LiveRunner on the in-process daemon's job manager and store
// (a real SQLite store in a temporary folder, a job simulated, passed and released over gRPC),
// fed by a fake cell link whose sample states and link state the test sets. What it checks: the
// as-ground record is checkpointed while live mode runs and completed at Stop, a new run keeps
// the previous record, samples from before Start are not followed, a source or link fault shows
// in the state and alerts once, and the stream's gaps reach the simulation.
#include <grpcpp/grpcpp.h>
#include <gtest/gtest.h>
#include <spdlog/spdlog.h>
#include <sys/stat.h>
#include <unistd.h>

#include <algorithm>
#include <atomic>
#include <filesystem>
#include <fstream>
#include <mutex>
#include <thread>

#include "daemon/live_runner.h"
#include "daemon/server.h"
#include "surfgrind/drivers/loopback_link.h"
#include "surfgrind/service/job.h"
#include "surfgrind/service/simulate.h"
#include "surfgrind/v1/service.grpc.pb.h"

namespace surfgrind::daemon {
namespace {

namespace fs = std::filesystem;
using namespace std::chrono_literals;
using drivers::LinkState;
using drivers::SampleClock;

// Poses and forces as a bus would give them: the test sets each sample's sequence and receipt
// time, and the sources' states.
class FakeCell final : public drivers::PoseSource, public drivers::ForceSource {
 public:
  std::string name() const override { return "fake"; }
  void Publish(uint64_t sequence, SampleClock::time_point received, const Eigen::Isometry3d& X_BT,
               double force_n) {
    std::lock_guard lock(mu_);
    drivers::ForceSample f;
    f.sequence = sequence;
    f.received = received;
    f.normal_n = force_n;
    force_ = f;
    drivers::PoseSample p;
    p.sequence = sequence;
    p.received = received;
    p.p_mm = X_BT.translation();
    p.q = Eigen::Quaterniond(X_BT.rotation());
    pose_ = p;
  }
  std::optional<drivers::PoseSample> LatestPose() const override {
    std::lock_guard lock(mu_);
    return pose_;
  }
  std::optional<drivers::ForceSample> LatestForce() const override {
    std::lock_guard lock(mu_);
    return force_;
  }
  LinkState pose_state() const override { return state; }
  LinkState force_state() const override { return state; }

  std::atomic<LinkState> state{LinkState::kMonitoring};

 private:
  mutable std::mutex mu_;
  std::optional<drivers::PoseSample> pose_;
  std::optional<drivers::ForceSample> force_;
};

// The plate of examples/plate_pass.json, coarse, WINKLER, one 30 mm pass, band +-1 mm: passes.
v1::Job SmallJob() {
  v1::Job job =
      service::LoadJobFile(fs::path(SURFGRIND_SOURCE_DIR) / "examples/plate_pass.json").job;
  job.mutable_workpiece()->mutable_sampling()->set_spacing_mm(1.0);
  job.mutable_cell()->mutable_wheel()->set_contact_model(v1::WINKLER);
  job.mutable_program()->mutable_paths(0)->mutable_points(1)->mutable_position_mm()->set_x(50);
  job.mutable_tolerance()->set_lower_mm(-1);
  job.mutable_tolerance()->set_upper_mm(1);
  return job;
}

// Polls until `done` holds; fails saying `what` otherwise.
template <typename F>
bool WaitFor(F done, std::chrono::milliseconds timeout = 10s) {
  const auto deadline = std::chrono::steady_clock::now() + timeout;
  while (std::chrono::steady_clock::now() < deadline) {
    if (done()) return true;
    std::this_thread::sleep_for(2ms);
  }
  return done();
}

class LiveRunnerTest : public ::testing::Test {
 protected:
  void SetUp() override {
    spdlog::set_level(spdlog::level::warn);
    dir_ = fs::temp_directory_path() /
           ("surfgrind_live_runner_" +
            std::string(::testing::UnitTest::GetInstance()->current_test_info()->name()) + "_" +
            std::to_string(::getpid()));
    fs::remove_all(dir_);
    fs::create_directories(dir_);
    ServerSettings s;
    s.store_dir = dir_;
    s.jobs.workers = 1;
    s.shutdown_grace_s = 2;
    daemon_ = std::make_unique<Daemon>(s, std::make_unique<drivers::LoopbackLink>());
    daemon_->Start();
    auto channel = grpc::CreateChannel("127.0.0.1:" + std::to_string(daemon_->port()),
                                       grpc::InsecureChannelCredentials());
    auto jobs = v1::JobService::NewStub(channel);
    auto releases = v1::ReleaseService::NewStub(channel);
    const v1::Job job = SmallJob();
    v1::SubmitProgramRequest req;
    *req.mutable_workpiece() = job.workpiece();
    *req.mutable_cell() = job.cell();
    *req.mutable_program() = job.program();
    *req.mutable_tolerance() = job.tolerance();
    v1::SubmitProgramResponse sub;
    {
      grpc::ClientContext ctx;
      ASSERT_TRUE(jobs->SubmitProgram(&ctx, req, &sub).ok());
    }
    job_id_ = sub.job_id();
    ASSERT_TRUE(
        WaitFor([&] { return daemon_->jobs().Snapshot(job_id_).state() == v1::SUCCEEDED; }, 60s));
    ASSERT_EQ(daemon_->jobs().Snapshot(job_id_).verdict(), v1::PASS);
    {
      grpc::ClientContext ctx;
      v1::ReleaseProgramRequest rel;
      rel.set_job_id(job_id_);
      rel.set_program_sha256(sub.program_sha256());
      v1::ReleaseProgramResponse rr;
      ASSERT_TRUE(releases->ReleaseProgram(&ctx, rel, &rr).ok());
    }
    const service::WorkpieceInputs in = service::WorkpieceFromProto(job.workpiece(), {});
    model_ = service::BuildModel(in);
    plan_ = service::PrepareSimulation(job, *model_, in.patches.size(), {});
    points_ = plan_.points;
  }
  void TearDown() override {
    runner_.reset();
    daemon_->Shutdown();
    daemon_.reset();
    fs::remove_all(dir_);
  }

  // Checkpoints every 50 ms, the sources read every 5 ms, a link alert after 300 ms of fault
  // (so that a short fault stays short on a loaded machine).
  LiveRunner& MakeRunner(LiveRunner::LinkStatusFn link = {}) {
    LiveRunnerOptions options;
    options.checkpoint_interval = 50ms;
    options.source_refresh = 5ms;
    options.link_alert_after = 300ms;
    runner_ = std::make_unique<LiveRunner>(daemon_->jobs(), daemon_->store(), &cell_, &cell_,
                                           live::CellCalibration{}, live::LiveBands{},
                                           std::move(link), options);
    return *runner_;
  }

  // Starts a run. Samples get receipt times from t_ on, after Start (as a bus gives them); the
  // last run's samples, whose times ran ahead of the clock, must be older than this Start.
  void StartRun() {
    std::this_thread::sleep_until(t_ + 1ms);
    runner_->Start(job_id_);
    t_ = SampleClock::now();
  }

  // The tool pose that puts the contact at planned point k (identity calibration).
  Eigen::Isometry3d ToolPose(size_t k) const {
    Eigen::Isometry3d X_WC = Eigen::Isometry3d::Identity();
    X_WC.linear() = points_[k].q_WC.toRotationMatrix();
    X_WC.translation() = points_[k].p_WC;
    return live::ToolPoseFor(live::CellCalibration{}, X_WC);
  }

  // Publishes planned points [from, to) as samples `sequence`, ... received 4 ms apart, and
  // waits until the runner has followed each.
  void Play(size_t from, size_t to, uint64_t& sequence) {
    for (size_t k = from; k < to; ++k) {
      t_ += 4ms;
      const uint64_t before = runner_->State().updates();
      cell_.Publish(sequence++, t_, ToolPose(k), points_[k].force_n);
      ASSERT_TRUE(WaitFor([&] { return runner_->State().updates() > before; })) << k;
    }
  }

  std::optional<std::string> Artefact(const std::string& name) {
    return daemon_->store().ReadArtefact(job_id_, name);
  }
  fs::path ArtefactPath(const std::string& name) const {
    return daemon_->store().ArtefactPath(job_id_, name);
  }
  static std::string Field(const std::string& json, const std::string& key) {
    const size_t at = json.find("\"" + key + "\": ");
    if (at == std::string::npos) return "";
    const size_t from = at + key.size() + 4;
    std::string v = json.substr(from, json.find_first_of(",\n", from) - from);
    if (!v.empty() && v.front() == '"') v = v.substr(1, v.size() - 2);
    return v;
  }
  static size_t Lines(const std::string& text) {
    return static_cast<size_t>(std::count(text.begin(), text.end(), '\n'));
  }

  fs::path dir_;
  std::unique_ptr<Daemon> daemon_;
  std::string job_id_;
  std::shared_ptr<const sim::WorkpieceModel> model_;
  service::PreparedSimulation plan_;
  std::vector<sim::ContactPoint> points_;
  FakeCell cell_;
  std::unique_ptr<LiveRunner> runner_;
  SampleClock::time_point t_ = SampleClock::now();  // the last sample's receipt time
};

TEST_F(LiveRunnerTest, CheckpointsTheRecordWhileRunningAndCompletesItAtStop) {
  LiveRunner& runner = MakeRunner();
  StartRun();
  // The run's first checkpoint comes at once: it started, nothing followed yet.
  ASSERT_TRUE(WaitFor([&] { return Artefact("live.json").has_value(); }));
  EXPECT_EQ(Field(*Artefact("live.json"), "updates"), "0");
  uint64_t seq = 1;
  Play(0, 40, seq);
  ASSERT_TRUE(WaitFor([&] {
    const auto j = Artefact("live.json");
    return j && Field(*j, "updates") != "0";
  }));
  // A checkpoint is whole: its sizes and update count are those of the files beside it (of
  // live.csv, its first live_csv_bytes: the writer may have appended more since).
  const std::string json = *Artefact("live.json");
  const std::string csv_now = *Artefact("live.csv");
  const std::string d = *Artefact("as_ground_d.f32");
  const size_t csv_bytes = std::stoull(Field(json, "live_csv_bytes"));
  ASSERT_GE(csv_now.size(), csv_bytes);
  const std::string csv = csv_now.substr(0, csv_bytes);
  EXPECT_EQ(Field(json, "state"), "running");
  EXPECT_EQ(Field(json, "job_id"), job_id_);
  EXPECT_EQ(Field(json, "run"), "1");
  const uint64_t updates = std::stoull(Field(json, "updates"));
  EXPECT_GE(updates, 1u);
  EXPECT_LE(updates, 40u);
  EXPECT_EQ(Lines(csv), updates + 1);
  EXPECT_EQ(csv.back(), '\n');
  EXPECT_EQ(d.size(), model_->size() * sizeof(float));
  EXPECT_EQ(Field(json, "as_ground_d_f32_bytes"), std::to_string(d.size()));
  EXPECT_EQ(Field(json, "surfels"), std::to_string(model_->size()));
  // From the second checkpoint on, live.csv grows in place: appended, not written anew (the
  // cost of a checkpoint does not grow with the run). A tail past the record, as a crash
  // between the lines and their live.json leaves it, is cut by the next checkpoint.
  struct stat before {};
  ASSERT_EQ(::stat(ArtefactPath("live.csv").c_str(), &before), 0);
  {
    std::ofstream torn(ArtefactPath("live.csv"), std::ios::app | std::ios::binary);
    torn << "999999,torn";
  }
  Play(40, points_.size(), seq);
  const v1::LiveState end = runner.Stop();
  struct stat after {};
  ASSERT_EQ(::stat(ArtefactPath("live.csv").c_str(), &after), 0);
  EXPECT_EQ(after.st_ino, before.st_ino) << "live.csv was replaced, not appended to";
  EXPECT_FALSE(end.running());
  EXPECT_EQ(end.updates(), points_.size());
  EXPECT_EQ(end.samples_dropped(), 0u);
  EXPECT_GE(runner.checkpoints_written(), 2u);
  EXPECT_EQ(runner.checkpoint_failures(), 0u);
  const std::string final_json = *Artefact("live.json");
  EXPECT_EQ(Field(final_json, "state"), "complete");
  EXPECT_EQ(Field(final_json, "updates"), std::to_string(points_.size()));
  const std::string final_csv = *Artefact("live.csv");
  EXPECT_EQ(Lines(final_csv), points_.size() + 1);
  EXPECT_EQ(final_csv.find("torn"), std::string::npos);
  EXPECT_EQ(Field(final_json, "live_csv_bytes"), std::to_string(final_csv.size()));
  EXPECT_EQ(final_csv.compare(0, csv.size(), csv), 0)
      << "a checkpoint's lines are kept as they were";
  EXPECT_EQ(Artefact("as_ground_d.f32")->size(), model_->size() * sizeof(float));
  EXPECT_TRUE(end.alerts().empty()) << end.alerts(0).what();
}

// live.csv removed under a running record (by hand, or a store tool): the next checkpoint
// starts it again with a header and the lines it had not written, instead of failing every
// checkpoint from then on.
TEST_F(LiveRunnerTest, ACsvRemovedWhileRunningStartsAgainInsteadOfFailingEveryCheckpoint) {
  LiveRunner& runner = MakeRunner();
  StartRun();
  uint64_t seq = 1;
  Play(0, 20, seq);
  // Every update so far checkpointed (every 50 ms here), so nothing is being written now.
  ASSERT_TRUE(WaitFor([&] {
    const auto j = Artefact("live.json");
    return j && Field(*j, "updates") == "20";
  }));
  const uint64_t lost = 20;
  ASSERT_TRUE(fs::remove(ArtefactPath("live.csv")));
  Play(20, points_.size(), seq);
  runner.Stop();
  EXPECT_EQ(runner.checkpoint_failures(), 0u);
  const std::string csv = *Artefact("live.csv");
  EXPECT_EQ(csv.rfind("update,unix_ms,", 0), 0u) << csv.substr(0, 80);
  EXPECT_EQ(Lines(csv), points_.size() - lost + 1) << "the header and the lines after the loss";
  EXPECT_EQ(Field(*Artefact("live.json"), "live_csv_bytes"), std::to_string(csv.size()));
}

TEST_F(LiveRunnerTest, StartingAgainKeepsThePreviousRunsRecord) {
  LiveRunner& runner = MakeRunner();
  uint64_t seq = 1;
  StartRun();
  Play(0, 30, seq);
  runner.Stop();
  const std::string json1 = *Artefact("live.json"), csv1 = *Artefact("live.csv"),
                    d1 = *Artefact("as_ground_d.f32");
  {
    // As a crash after lines but before their live.json leaves it: not part of run 1's record.
    std::ofstream torn(ArtefactPath("live.csv"), std::ios::app | std::ios::binary);
    torn << "31,torn";
  }
  StartRun();
  EXPECT_EQ(*Artefact("live-1.json"), json1);
  EXPECT_EQ(*Artefact("live-1.csv"), csv1);
  EXPECT_EQ(*Artefact("as_ground_d-1.f32"), d1);
  Play(0, 10, seq);
  runner.Stop();
  EXPECT_EQ(Field(*Artefact("live.json"), "run"), "2");
  EXPECT_EQ(Lines(*Artefact("live.csv")), 11u);
  EXPECT_EQ(*Artefact("live-1.csv"), csv1);
  // A third run keeps the second as run 2, and run 1 stays.
  StartRun();
  runner.Stop();
  EXPECT_EQ(Field(*Artefact("live-2.json"), "run"), "2");
  EXPECT_EQ(*Artefact("live-1.json"), json1);
  EXPECT_EQ(Field(*Artefact("live.json"), "run"), "3");
}

TEST_F(LiveRunnerTest, SamplesFromBeforeStartAreNotFollowedAndSequenceZeroIs) {
  // The cell's last sample from before the run (a stream that stopped 5 s ago): following it
  // would give the run's first sample 5 s of dwell.
  cell_.Publish(7, SampleClock::now() - 5s, ToolPose(0), 20);
  LiveRunner& runner = MakeRunner();
  StartRun();
  std::this_thread::sleep_for(30ms);
  EXPECT_EQ(runner.State().updates(), 0u);
  // A new stream whose first sequence number is 0 (a CAN counter starts there).
  uint64_t seq = 0;
  Play(10, 12, seq);
  const v1::LiveState s = runner.State();
  EXPECT_EQ(s.updates(), 2u);
  EXPECT_EQ(s.samples_dropped(), 0u);
  EXPECT_NEAR(s.contact_mm().x(), points_[11].p_WC.x(), 1e-6);
  // Two samples 4 ms apart: one 4 ms dwell of removal, far below what 5 s would grind.
  const double one_dwell = s.removed_volume_mm3();
  EXPECT_GT(one_dwell, 0);
  runner.Stop();
}

TEST_F(LiveRunnerTest, AGapInTimeReachesTheSimulationWithoutASequenceGap) {
  // Ten samples 4 ms apart teach the runner the stream's period; then one comes 84 ms later
  // at planned point 30 with the next sequence number (an 8-bit counter that wrapped, or a
  // polled source): 20 samples were missed, and the simulation must be told so. The stored
  // as-ground record is then exactly that of LiveSimulation fed the same with missed = 20.
  LiveRunner& runner = MakeRunner();
  StartRun();
  std::vector<std::pair<size_t, SampleClock::duration>> samples;
  for (size_t k = 0; k < 10; ++k) samples.emplace_back(k, 4ms);
  samples.emplace_back(30, 84ms);
  uint64_t seq = 1;
  for (const auto& [k, dt] : samples) {
    t_ += dt;
    const uint64_t before = runner.State().updates();
    cell_.Publish(seq++, t_, ToolPose(k), points_[k].force_n);
    ASSERT_TRUE(WaitFor([&] { return runner.State().updates() > before; })) << k;
  }
  EXPECT_EQ(runner.Stop().samples_dropped(), 0u);  // by sequence: none
  const std::string d = *Artefact("as_ground_d.f32");
  auto reference = [&](uint64_t missed_at_gap) {
    live::LiveSimulation live(*model_, plan_);
    for (size_t i = 0; i < samples.size(); ++i) {
      const Eigen::Isometry3d X_BT = ToolPose(samples[i].first);
      Eigen::Isometry3d X = Eigen::Isometry3d::Identity();  // as the runner rebuilds it
      X.linear() = Eigen::Quaterniond(X_BT.rotation()).normalized().toRotationMatrix();
      X.translation() = X_BT.translation();
      const double dt_s = i == 0 ? 0.0 : std::chrono::duration<double>(samples[i].second).count();
      live.Feed(live::ContactFrameOf(live::CellCalibration{}, X), points_[samples[i].first].force_n,
                dt_s, i + 1 == samples.size() ? missed_at_gap : 0);
    }
    const auto& st = live.state().d_mm;
    return std::string(reinterpret_cast<const char*>(st.data()), st.size() * sizeof(float));
  };
  EXPECT_TRUE(d == reference(20)) << "expected the record of a gap of 20 missed samples";
  EXPECT_FALSE(d == reference(0));
}

TEST_F(LiveRunnerTest, AStaleSourceShowsAsAFaultAndAlertsOncePerFault) {
  LiveRunner& runner = MakeRunner();
  StartRun();
  uint64_t seq = 1;
  Play(0, 20, seq);
  ASSERT_TRUE(WaitFor([&] { return runner.State().pose_source() == "fake: monitoring"; }));
  cell_.state = LinkState::kFault;  // no sample comes, the source goes stale
  ASSERT_TRUE(WaitFor([&] { return runner.State().alerts_size() == 1; }));
  v1::LiveState s = runner.State();
  EXPECT_EQ(s.pose_source(), "fake: fault");
  EXPECT_EQ(s.alerts(0).kind(), "link");
  EXPECT_EQ(s.alerts(0).update(), 20u);
  EXPECT_NE(s.alerts(0).what().find("the pose source fake is in fault"), std::string::npos)
      << s.alerts(0).what();
  std::this_thread::sleep_for(100ms);
  EXPECT_EQ(runner.State().alerts_size(), 1) << "one alert per fault, not one per refresh";
  cell_.state = LinkState::kMonitoring;
  Play(20, 30, seq);
  ASSERT_TRUE(WaitFor([&] { return runner.State().pose_source() == "fake: monitoring"; }));
  // A fault shorter than link_alert_after (300 ms here) shows, but does not alert.
  cell_.state = LinkState::kFault;
  ASSERT_TRUE(WaitFor([&] { return runner.State().pose_source() == "fake: fault"; }));
  cell_.state = LinkState::kMonitoring;
  ASSERT_TRUE(WaitFor([&] { return runner.State().pose_source() == "fake: monitoring"; }));
  EXPECT_EQ(runner.State().alerts_size(), 1);
  // A second long fault alerts again.
  cell_.state = LinkState::kFault;
  ASSERT_TRUE(WaitFor([&] { return runner.State().alerts_size() == 2; }));
  cell_.state = LinkState::kMonitoring;
  // At the program's last planned point, a stream that stops is the end, not a fault.
  Play(30, points_.size(), seq);
  cell_.state = LinkState::kFault;
  std::this_thread::sleep_for(400ms);
  EXPECT_EQ(runner.State().pose_source(), "fake: fault");
  EXPECT_EQ(runner.State().alerts_size(), 2);
  runner.Stop();
}

TEST_F(LiveRunnerTest, TheCellLinksStateShowsBesideTheSourcesAndItsFaultAlerts) {
  std::mutex mu;
  drivers::LinkStatus link;
  link.state = LinkState::kArmed;
  LiveRunner& runner = MakeRunner([&] {
    std::lock_guard lock(mu);
    return link;
  });
  StartRun();
  uint64_t seq = 1;
  Play(0, 20, seq);
  ASSERT_TRUE(WaitFor(
      [&] { return runner.State().pose_source() == "fake: monitoring (cell link armed)"; }));
  EXPECT_EQ(runner.State().force_source(), "fake: monitoring (cell link armed)");
  {
    std::lock_guard lock(mu);
    link.state = LinkState::kFault;
    link.detail = "the cell reports a fault in its heartbeat";
  }
  // The samples go on; the link's fault shows and alerts.
  for (size_t k = 20; k < 40; ++k) {
    Play(k, k + 1, seq);
    std::this_thread::sleep_for(2ms);
  }
  ASSERT_TRUE(WaitFor([&] { return runner.State().alerts_size() == 1; }));
  v1::LiveState s = runner.State();
  EXPECT_EQ(s.pose_source(),
            "fake: monitoring (cell link fault: the cell reports a fault in its heartbeat)");
  EXPECT_EQ(s.alerts(0).kind(), "link");
  EXPECT_NE(s.alerts(0).what().find("the cell link is in fault: the cell reports a fault in its "
                                    "heartbeat after update "),
            std::string::npos)
      << s.alerts(0).what();
  {
    std::lock_guard lock(mu);
    link.state = LinkState::kArmed;
    link.detail.clear();
  }
  ASSERT_TRUE(WaitFor(
      [&] { return runner.State().pose_source() == "fake: monitoring (cell link armed)"; }));
  Play(40, 50, seq);
  EXPECT_EQ(runner.Stop().alerts_size(), 1);
}

}  // namespace
}  // namespace surfgrind::daemon
