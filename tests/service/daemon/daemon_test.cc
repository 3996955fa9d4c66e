// The daemon in process: the real gRPC server on 127.0.0.1 port 0, real stubs over loopback,
// a real SQLite store in a temporary folder, and the loopback controller link.
#include <grpcpp/grpcpp.h>
#include <gtest/gtest.h>
#include <spdlog/spdlog.h>
#include <unistd.h>

#include <atomic>
#include <cmath>
#include <cstring>
#include <filesystem>
#include <thread>

#include "../../drivers/modbus/modbus_test_support.h"
#include "daemon/server.h"
#include "health_check.h"
#include "surfgrind/drivers/loopback_link.h"
#include "surfgrind/drivers/loopback_sources.h"
#include "surfgrind/service/job.h"
#include "surfgrind/service/simulate.h"
#include "surfgrind/store/sha256.h"
#include "surfgrind/v1/service.grpc.pb.h"

namespace surfgrind::daemon {
namespace {

namespace fs = std::filesystem;

fs::path TempDir(const std::string& name) {
  const fs::path p =
      fs::temp_directory_path() / ("surfgrind_daemon_" + name + "_" + std::to_string(::getpid()));
  fs::remove_all(p);
  fs::create_directories(p);
  return p;
}

// The plate of examples/plate_pass.json at a coarser spacing, with a short WINKLER pass: fast
// enough for many jobs per test.
v1::Job SmallJob(double force_n = 20, double x_end = 30) {
  v1::Job job =
      service::LoadJobFile(fs::path(SURFGRIND_SOURCE_DIR) / "examples/plate_pass.json").job;
  job.mutable_workpiece()->mutable_sampling()->set_spacing_mm(1.0);
  job.mutable_cell()->mutable_wheel()->set_contact_model(v1::WINKLER);
  auto* path = job.mutable_program()->mutable_paths(0);
  path->mutable_points(0)->set_force_n(force_n);
  path->mutable_points(1)->set_force_n(force_n);
  path->mutable_points(1)->mutable_position_mm()->set_x(x_end);
  return job;
}

v1::SubmitProgramRequest RequestOf(const v1::Job& job) {
  v1::SubmitProgramRequest r;
  *r.mutable_workpiece() = job.workpiece();
  *r.mutable_cell() = job.cell();
  *r.mutable_program() = job.program();
  *r.mutable_tolerance() = job.tolerance();
  return r;
}

// The same job simulated directly through the library, without the daemon: the reference for
// what the daemon's result must be.
v1::SimulationResult Offline(const v1::Job& job) {
  const service::WorkpieceInputs in = service::WorkpieceFromProto(job.workpiece(), {});
  const auto model = service::BuildModel(in);
  const auto prepared = service::PrepareSimulation(job, *model, in.patches.size(), {});
  return service::Simulate(*model, prepared, {}).result;
}

class DaemonTest : public ::testing::Test {
 protected:
  void StartDaemon(std::vector<Token> tokens = {}, int workers = 2, int queue = 64,
                   std::optional<drivers::modbus::HandshakeServerConfig> plc = std::nullopt) {
    ServerSettings s;
    s.plc = std::move(plc);
    s.store_dir = dir_;
    s.tokens = std::move(tokens);
    s.jobs.workers = workers;
    s.jobs.queue_capacity = queue;
    s.shutdown_grace_s = 2;
    s.poses = &sources_;
    s.forces = &sources_;  // calibration: identity, so X_WC is the inverse of the tool pose
    auto link = std::make_unique<drivers::LoopbackLink>();
    link_ = link.get();
    daemon_ = std::make_unique<Daemon>(s, std::move(link));
    daemon_->Start();
    channel_ = grpc::CreateChannel("127.0.0.1:" + std::to_string(daemon_->port()),
                                   grpc::InsecureChannelCredentials());
    jobs_ = v1::JobService::NewStub(channel_);
    cells_ = v1::CellService::NewStub(channel_);
    workpieces_ = v1::WorkpieceService::NewStub(channel_);
    queries_ = v1::ErrorQueryService::NewStub(channel_);
    releases_ = v1::ReleaseService::NewStub(channel_);
    plc_programs_ = v1::PlcProgramService::NewStub(channel_);
  }
  void SetUp() override {
    spdlog::set_level(spdlog::level::warn);  // the daemon's info lines would drown the output
    dir_ = TempDir(::testing::UnitTest::GetInstance()->current_test_info()->name());
  }
  void TearDown() override {
    if (daemon_) daemon_->Shutdown();
    daemon_.reset();
    fs::remove_all(dir_);
  }

  std::unique_ptr<grpc::ClientContext> Ctx(const std::string& token = "") {
    auto ctx = std::make_unique<grpc::ClientContext>();
    if (!token.empty()) ctx->AddMetadata("authorization", "Bearer " + token);
    ctx->set_deadline(std::chrono::system_clock::now() + std::chrono::seconds(60));
    return ctx;
  }

  v1::SubmitProgramResponse Submit(const v1::SubmitProgramRequest& r,
                                   const std::string& token = "") {
    v1::SubmitProgramResponse resp;
    auto ctx = Ctx(token);
    const grpc::Status s = jobs_->SubmitProgram(ctx.get(), r, &resp);
    EXPECT_TRUE(s.ok()) << s.error_message();
    return resp;
  }

  // Watches to the end; returns every snapshot received.
  std::vector<v1::JobSnapshot> Watch(const std::string& job_id, grpc::Status* status = nullptr) {
    auto ctx = Ctx();
    v1::WatchJobRequest req;
    req.set_job_id(job_id);
    req.set_min_interval_ms(10);
    auto reader = jobs_->WatchJob(ctx.get(), req);
    std::vector<v1::JobSnapshot> out;
    v1::JobSnapshot s;
    while (reader->Read(&s)) out.push_back(s);
    const grpc::Status st = reader->Finish();
    if (status) *status = st;
    return out;
  }

  v1::GetResultResponse Result(const std::string& job_id) {
    v1::GetResultRequest req;
    req.set_job_id(job_id);
    v1::GetResultResponse resp;
    auto ctx = Ctx();
    EXPECT_TRUE(jobs_->GetResult(ctx.get(), req, &resp).ok());
    return resp;
  }

  fs::path dir_;
  drivers::LoopbackSources sources_;
  drivers::LoopbackLink* link_ = nullptr;
  std::unique_ptr<Daemon> daemon_;
  std::shared_ptr<grpc::Channel> channel_;
  std::unique_ptr<v1::JobService::Stub> jobs_;
  std::unique_ptr<v1::CellService::Stub> cells_;
  std::unique_ptr<v1::WorkpieceService::Stub> workpieces_;
  std::unique_ptr<v1::ErrorQueryService::Stub> queries_;
  std::unique_ptr<v1::ReleaseService::Stub> releases_;
  std::unique_ptr<v1::PlcProgramService::Stub> plc_programs_;
};

TEST_F(DaemonTest, WholeFlowMatchesTheOfflineSimulation) {
  StartDaemon();
  const v1::Job job = SmallJob();
  const v1::SimulationResult offline = Offline(job);

  // A stored cell, referred to by name.
  v1::PutCellRequest put;
  put.set_name("cell-a");
  *put.mutable_cell() = job.cell();
  v1::CellInfo cell;
  {
    auto ctx = Ctx();
    ASSERT_TRUE(cells_->PutCell(ctx.get(), put, &cell).ok());
  }
  EXPECT_EQ(cell.version(), 1u);
  v1::SubmitProgramRequest req = RequestOf(job);
  req.set_cell_name("cell-a");
  const v1::SubmitProgramResponse sub = Submit(req);
  ASSERT_FALSE(sub.job_id().empty());
  // The program hash is the SHA-256 of the program's deterministic serialization.
  std::string bytes;
  {
    google::protobuf::io::StringOutputStream stream(&bytes);
    google::protobuf::io::CodedOutputStream coded(&stream);
    coded.SetSerializationDeterministic(true);
    job.program().SerializeToCodedStream(&coded);
  }
  EXPECT_EQ(sub.program_sha256(), store::Sha256Hex(bytes));

  const auto snapshots = Watch(sub.job_id());
  ASSERT_FALSE(snapshots.empty());
  EXPECT_EQ(snapshots.back().state(), v1::SUCCEEDED);
  for (size_t k = 1; k < snapshots.size(); ++k) {  // progress never goes back
    EXPECT_GE(snapshots[k].points_done(), snapshots[k - 1].points_done());
  }
  EXPECT_EQ(snapshots.back().points_done(), offline.contact_points());
  const v1::GetResultResponse r = Result(sub.job_id());
  EXPECT_EQ(r.job().cell_name(), "cell-a");
  EXPECT_EQ(r.job().cell_version(), 1u);
  EXPECT_EQ(r.result().verdict(), offline.verdict());
  EXPECT_EQ(r.result().contact_points(), offline.contact_points());
  EXPECT_NEAR(r.result().removed_volume_mm3(), offline.removed_volume_mm3(),
              1e-9 * offline.removed_volume_mm3());
  EXPECT_EQ(r.result().classes().undercut_count(), offline.classes().undercut_count());

  // Error at a point: the nearest surfel of the predicted surface. The pass ground y in
  // [12.5, 37.5] at x in [20, 30]; at (25, 25) the material is lowered, far off it it is not.
  v1::ErrorAtPointsRequest at;
  at.set_job_id(sub.job_id());
  auto* p = at.add_points_mm();
  p->set_x(25);
  p->set_y(25);
  p->set_z(0.2);
  auto* far = at.add_points_mm();
  far->set_x(90);
  far->set_y(5);
  far->set_z(0.2);
  v1::ErrorAtPointsResponse e;
  {
    auto ctx = Ctx();
    ASSERT_TRUE(queries_->ErrorAtPoints(ctx.get(), at, &e).ok());
  }
  ASSERT_EQ(e.points_size(), 2);
  EXPECT_LT(e.points(0).error_mm(), 0.2 - 1e-3);   // ground
  EXPECT_NEAR(e.points(1).error_mm(), 0.2, 1e-6);  // untouched allowance
  EXPECT_EQ(e.points(1).error_class(), v1::UNDERCUT);
  // The surfel is the nearest on a 1 mm grid lying at z = 0 + d: within half a diagonal in x, y.
  EXPECT_LT(std::hypot(e.points(1).surfel_mm().x() - 90, e.points(1).surfel_mm().y() - 5), 0.75);
  EXPECT_NEAR(e.points(1).distance_mm(),
              std::hypot(e.points(1).surfel_mm().x() - 90, e.points(1).surfel_mm().y() - 5,
                         e.points(1).surfel_mm().z() - 0.2),
              1e-5);

  // Statistics over the whole part equal the result's; a box away from the pass is untouched.
  v1::ErrorStatisticsRequest st;
  st.set_job_id(sub.job_id());
  v1::ErrorStatisticsResponse stats;
  {
    auto ctx = Ctx();
    ASSERT_TRUE(queries_->ErrorStatistics(ctx.get(), st, &stats).ok());
  }
  EXPECT_NEAR(stats.error().max_mm(), offline.error().max_mm(), 1e-9);
  EXPECT_NEAR(stats.error().min_mm(), offline.error().min_mm(), 1e-9);
  st.mutable_box()->mutable_min_mm()->set_x(60);
  st.mutable_box()->mutable_min_mm()->set_y(0);
  st.mutable_box()->mutable_min_mm()->set_z(-1);
  st.mutable_box()->mutable_max_mm()->set_x(100);
  st.mutable_box()->mutable_max_mm()->set_y(50);
  st.mutable_box()->mutable_max_mm()->set_z(1);
  {
    auto ctx = Ctx();
    ASSERT_TRUE(queries_->ErrorStatistics(ctx.get(), st, &stats).ok());
  }
  EXPECT_GT(stats.surfels(), 0u);
  EXPECT_NEAR(stats.error().min_mm(), 0.2, 1e-6);
  EXPECT_NEAR(stats.error().max_mm(), 0.2, 1e-6);

  // The error map streams in chunks that add up to a PNG whose SHA-256 the last chunk names.
  v1::ArtefactRequest ar;
  ar.set_job_id(sub.job_id());
  auto ctx = Ctx();
  auto reader = queries_->GetErrorMap(ctx.get(), ar);
  std::string png, sha;
  v1::Chunk chunk;
  while (reader->Read(&chunk)) {
    EXPECT_EQ(chunk.offset(), png.size());
    png += chunk.data();
    if (!chunk.sha256().empty()) sha = chunk.sha256();
  }
  ASSERT_TRUE(reader->Finish().ok());
  ASSERT_GT(png.size(), 8u);
  EXPECT_EQ(png.substr(0, 8), std::string("\x89PNG\r\n\x1a\n", 8));
  EXPECT_EQ(sha, store::Sha256Hex(png));
}

TEST_F(DaemonTest, SecondJobOnTheSameWorkpieceUsesTheCachedModel) {
  StartDaemon();
  const v1::Job job = SmallJob();
  const auto a = Submit(RequestOf(job));
  Watch(a.job_id());
  const auto b = Submit(RequestOf(SmallJob(25)));
  Watch(b.job_id());
  // Content-addressed: the same inline workpiece is one workpiece.
  EXPECT_EQ(Result(a.job_id()).job().workpiece_id(), Result(b.job_id()).job().workpiece_id());
  const std::string page = daemon_->registry().Render();
  EXPECT_NE(page.find("surfgrind_model_requests_total{source=\"built\"} 1"), std::string::npos)
      << page;
  EXPECT_NE(page.find("surfgrind_model_requests_total{source=\"cache\"} 1"), std::string::npos);
}

TEST_F(DaemonTest, IdempotencyKeyReturnsTheFirstJob) {
  StartDaemon();
  v1::SubmitProgramRequest r = RequestOf(SmallJob());
  r.set_idempotency_key("plc-42");
  const auto a = Submit(r);
  const auto b = Submit(r);
  EXPECT_EQ(a.job_id(), b.job_id());
  EXPECT_FALSE(a.existing());
  EXPECT_TRUE(b.existing());
  r.mutable_program()->set_name("another");
  v1::SubmitProgramResponse resp;
  auto ctx = Ctx();
  const grpc::Status s = jobs_->SubmitProgram(ctx.get(), r, &resp);
  EXPECT_EQ(s.error_code(), grpc::StatusCode::FAILED_PRECONDITION);
  EXPECT_NE(s.error_message().find("idempotencyKey"), std::string::npos) << s.error_message();
}

struct BadRequest {
  const char* name;
  std::function<void(v1::SubmitProgramRequest&)> spoil;
  grpc::StatusCode code;
  const char* message;  // a part of the message: the field path and the reason
};

TEST_F(DaemonTest, BadRequestsGetTheirCodeAndFieldPath) {
  StartDaemon();
  const std::vector<BadRequest> cases = {
      {"nan coordinate",
       [](auto& r) {
         r.mutable_program()->mutable_paths(0)->mutable_points(0)->mutable_position_mm()->set_x(
             NAN);
       },
       grpc::StatusCode::INVALID_ARGUMENT, "program.paths[0].points[0].positionMm"},
      {"bad quaternion",
       [](auto& r) {
         r.mutable_program()->mutable_paths(0)->mutable_points(1)->mutable_orientation()->set_w(2);
       },
       grpc::StatusCode::INVALID_ARGUMENT, "program.paths[0].points[1].orientation"},
      {"negative feed",
       [](auto& r) {
         r.mutable_program()->mutable_paths(0)->mutable_points(0)->set_feed_mm_per_s(-1);
       },
       grpc::StatusCode::INVALID_ARGUMENT, "feedMmPerS"},
      {"empty program", [](auto& r) { r.mutable_program()->clear_paths(); },
       grpc::StatusCode::INVALID_ARGUMENT, "program"},
      {"no tolerance", [](auto& r) { r.clear_tolerance(); }, grpc::StatusCode::INVALID_ARGUMENT,
       "tolerance"},
      {"inverted band", [](auto& r) { r.mutable_tolerance()->set_lower_mm(1); },
       grpc::StatusCode::INVALID_ARGUMENT, "tolerance"},
      {"bad wheel", [](auto& r) { r.mutable_cell()->mutable_wheel()->set_radius_mm(-5); },
       grpc::StatusCode::INVALID_ARGUMENT, "cell.wheel.radiusMm"},
      {"infeed past the rubber",  // 25 mm into 20 mm of rubber: the hub; refused at submission
       [](auto& r) {
         auto* p = r.mutable_program()->mutable_paths(0)->mutable_points(0);
         p->set_infeed_mm(25);
         r.mutable_cell()->mutable_wheel()->set_rubber_thickness_mm(20);
       },
       grpc::StatusCode::INVALID_ARGUMENT, "program.paths[0].points[0].infeedMm"},
      {"unknown workpiece", [](auto& r) { r.set_workpiece_id("feedbeef"); },
       grpc::StatusCode::NOT_FOUND, "workpieceId"},
      {"unknown cell", [](auto& r) { r.set_cell_name("nope"); }, grpc::StatusCode::NOT_FOUND,
       "cellName"},
      {"server file path",
       [](auto& r) { r.mutable_workpiece()->mutable_design()->set_step_file("/etc/passwd"); },
       grpc::StatusCode::INVALID_ARGUMENT, "workpiece.design.stepFile"},
      {"no workpiece", [](auto& r) { r.clear_workpiece(); }, grpc::StatusCode::INVALID_ARGUMENT,
       "workpieceId"},
      {"huge key", [](auto& r) { r.set_idempotency_key(std::string(200, 'k')); },
       grpc::StatusCode::INVALID_ARGUMENT, "idempotencyKey"},
  };
  for (const BadRequest& c : cases) {
    v1::SubmitProgramRequest r = RequestOf(SmallJob());
    c.spoil(r);
    v1::SubmitProgramResponse resp;
    auto ctx = Ctx();
    const grpc::Status s = jobs_->SubmitProgram(ctx.get(), r, &resp);
    EXPECT_EQ(s.error_code(), c.code) << c.name << ": " << s.error_message();
    EXPECT_NE(s.error_message().find(c.message), std::string::npos)
        << c.name << ": " << s.error_message();
  }
  // Unknown ids on the other RPCs.
  v1::GetJobRequest g;
  g.set_job_id("j-0000000000000000");
  v1::JobSnapshot snap;
  auto ctx = Ctx();
  EXPECT_EQ(jobs_->GetJob(ctx.get(), g, &snap).error_code(), grpc::StatusCode::NOT_FOUND);
  grpc::Status watch_status;
  Watch("j-0000000000000000", &watch_status);
  EXPECT_EQ(watch_status.error_code(), grpc::StatusCode::NOT_FOUND);
  // Nothing bad was stored: the store has no job.
  v1::ListJobsRequest list;
  v1::ListJobsResponse jobs;
  auto ctx2 = Ctx();
  ASSERT_TRUE(jobs_->ListJobs(ctx2.get(), list, &jobs).ok());
  EXPECT_EQ(jobs.jobs_size(), 0);
}

TEST_F(DaemonTest, ProgramOverTheMessageLimitIsResourceExhaustedButLargeProgramsFit) {
  StartDaemon();
  // 100,000 points (about 9 MB) pass the raised limit and are validated...
  v1::SubmitProgramRequest r = RequestOf(SmallJob());
  auto* path = r.mutable_program()->mutable_paths(0);
  const v1::PathPoint first = path->points(0);
  path->clear_points();
  for (int k = 0; k < 100000; ++k) *path->add_points() = first;  // all at one spot
  r.mutable_program()->mutable_paths(0)->mutable_points(99999)->set_feed_mm_per_s(-1);
  v1::SubmitProgramResponse resp;
  auto ctx = Ctx();
  grpc::Status s = jobs_->SubmitProgram(ctx.get(), r, &resp);
  EXPECT_EQ(s.error_code(), grpc::StatusCode::INVALID_ARGUMENT) << s.error_message();
  EXPECT_NE(s.error_message().find("points[99999]"), std::string::npos) << s.error_message();
  // ...while a message over 64 MiB is refused by gRPC itself.
  v1::SubmitProgramRequest big = RequestOf(SmallJob());
  big.set_idempotency_key("x");
  big.mutable_program()->set_name(std::string(65u << 20, 'a'));
  auto ctx2 = Ctx();
  s = jobs_->SubmitProgram(ctx2.get(), big, &resp);
  EXPECT_EQ(s.error_code(), grpc::StatusCode::RESOURCE_EXHAUSTED) << s.error_message();
}

TEST_F(DaemonTest, ReleaseGate) {
  StartDaemon();
  // A passing job: the plate's allowance is inside a wide band, so PASS without grinding much.
  v1::Job pass_job = SmallJob(5);
  pass_job.mutable_tolerance()->set_lower_mm(-1);
  pass_job.mutable_tolerance()->set_upper_mm(1);
  const auto pass = Submit(RequestOf(pass_job));
  const auto reject = Submit(RequestOf(SmallJob()));  // 0.2 mm allowance against +-0.02: undercut
  Watch(pass.job_id());
  Watch(reject.job_id());
  ASSERT_EQ(Result(pass.job_id()).result().verdict(), v1::PASS);
  ASSERT_EQ(Result(reject.job_id()).result().verdict(), v1::REJECTED);

  auto release = [&](const std::string& id, const std::string& sha) {
    v1::ReleaseProgramRequest req;
    req.set_job_id(id);
    req.set_program_sha256(sha);
    v1::ReleaseProgramResponse resp;
    auto ctx = Ctx();
    return releases_->ReleaseProgram(ctx.get(), req, &resp);
  };
  grpc::Status s = release(reject.job_id(), reject.program_sha256());
  EXPECT_EQ(s.error_code(), grpc::StatusCode::FAILED_PRECONDITION);
  EXPECT_NE(s.error_message().find("REJECTED"), std::string::npos) << s.error_message();
  s = release(pass.job_id(), std::string(64, '0'));
  EXPECT_EQ(s.error_code(), grpc::StatusCode::FAILED_PRECONDITION);
  EXPECT_NE(s.error_message().find("programSha256"), std::string::npos) << s.error_message();
  link_->SetFault("controller reports E-stop");  // a stale / faulted link
  s = release(pass.job_id(), pass.program_sha256());
  EXPECT_EQ(s.error_code(), grpc::StatusCode::FAILED_PRECONDITION);
  EXPECT_NE(s.error_message().find("E-stop"), std::string::npos) << s.error_message();
  EXPECT_EQ(link_->received_count(), 0u);

  link_->ResetFault();
  link_->Arm();
  s = release(pass.job_id(), pass.program_sha256());
  ASSERT_TRUE(s.ok()) << s.error_message();
  ASSERT_EQ(link_->received_count(), 1u);
  const drivers::ReleasedProgram got = link_->received()[0];
  EXPECT_EQ(got.program_sha256, pass.program_sha256());
  ASSERT_EQ(got.paths.size(), 1u);
  ASSERT_EQ(got.paths[0].points.size(), 2u);
  EXPECT_DOUBLE_EQ(got.paths[0].points[1].p_WC_mm.x(), 30);
  EXPECT_DOUBLE_EQ(got.paths[0].points[1].force_n, 5);

  // Every refusal and the release are in the audit log, in order.
  v1::ListAuditRequest la;
  v1::ListAuditResponse audit;
  auto ctx = Ctx();
  ASSERT_TRUE(releases_->ListAudit(ctx.get(), la, &audit).ok());
  ASSERT_EQ(audit.entries_size(), 4);
  EXPECT_EQ(audit.entries(0).outcome(), "refused");
  EXPECT_EQ(audit.entries(0).job_id(), reject.job_id());
  EXPECT_EQ(audit.entries(1).outcome(), "refused");
  EXPECT_EQ(audit.entries(2).outcome(), "refused");
  EXPECT_NE(audit.entries(2).reason().find("E-stop"), std::string::npos);
  EXPECT_EQ(audit.entries(3).outcome(), "released");
  EXPECT_EQ(audit.entries(3).program_sha256(), pass.program_sha256());
  EXPECT_FALSE(audit.entries(3).peer().empty());
  EXPECT_TRUE(Result(pass.job_id()).job().released());
}

TEST_F(DaemonTest, TokensAndRoles) {
  StartDaemon({{"ops", "operator-token-0123456789", Role::kOperator},
               {"plc", "controller-token-0123456789", Role::kController},
               {"eye", "viewer-token-0123456789", Role::kViewer}});
  const v1::SubmitProgramRequest r = RequestOf(SmallJob());
  v1::SubmitProgramResponse resp;
  {
    auto ctx = Ctx();  // no token
    const grpc::Status s = jobs_->SubmitProgram(ctx.get(), r, &resp);
    EXPECT_EQ(s.error_code(), grpc::StatusCode::UNAUTHENTICATED) << s.error_message();
  }
  {
    auto ctx = Ctx("not-a-token-of-ours-at-all");
    EXPECT_EQ(jobs_->SubmitProgram(ctx.get(), r, &resp).error_code(),
              grpc::StatusCode::UNAUTHENTICATED);
  }
  {
    auto ctx = Ctx("viewer-token-0123456789");  // a viewer cannot submit
    const grpc::Status s = jobs_->SubmitProgram(ctx.get(), r, &resp);
    EXPECT_EQ(s.error_code(), grpc::StatusCode::PERMISSION_DENIED);
    EXPECT_NE(s.error_message().find("viewer"), std::string::npos) << s.error_message();
  }
  const auto ok = Submit(r, "operator-token-0123456789");
  EXPECT_FALSE(ok.job_id().empty());
  EXPECT_EQ(ok.job().submitted_by(), "ops");
  {
    // An operator cannot release; a controller can try (and is refused by the gate, not auth).
    v1::ReleaseProgramRequest rel;
    rel.set_job_id(ok.job_id());
    rel.set_program_sha256(ok.program_sha256());
    v1::ReleaseProgramResponse rr;
    auto ctx = Ctx("operator-token-0123456789");
    EXPECT_EQ(releases_->ReleaseProgram(ctx.get(), rel, &rr).error_code(),
              grpc::StatusCode::PERMISSION_DENIED);
    auto ctx2 = Ctx("controller-token-0123456789");
    EXPECT_EQ(releases_->ReleaseProgram(ctx2.get(), rel, &rr).error_code(),
              grpc::StatusCode::FAILED_PRECONDITION);
    // Both refusals are audited, the one for the role too, with who asked.
    v1::ListAuditRequest la;
    v1::ListAuditResponse audit;
    auto ctx3 = Ctx("viewer-token-0123456789");
    ASSERT_TRUE(releases_->ListAudit(ctx3.get(), la, &audit).ok());
    ASSERT_EQ(audit.entries_size(), 2);
    EXPECT_EQ(audit.entries(0).outcome(), "refused");
    EXPECT_NE(audit.entries(0).reason().find("operator"), std::string::npos);
    EXPECT_EQ(audit.entries(1).who(), "plc");
  }
  {
    v1::GetJobRequest g;
    g.set_job_id(ok.job_id());
    v1::JobSnapshot snap;
    auto ctx = Ctx("viewer-token-0123456789");
    EXPECT_TRUE(jobs_->GetJob(ctx.get(), g, &snap).ok());
  }
}

TEST_F(DaemonTest, CancelKeepsThePartialResultAndIsIdempotent) {
  StartDaemon({}, 1);
  // A long pass (ELASTIC_LAYER over 60 mm at 0.25 mm steps) so the cancel lands while it runs.
  v1::Job job = SmallJob(20, 80);
  job.mutable_cell()->mutable_wheel()->set_contact_model(v1::ELASTIC_LAYER);
  const auto sub = Submit(RequestOf(job));
  // Wait until it simulates, then cancel twice.
  for (int k = 0; k < 2000; ++k) {
    v1::GetJobRequest g;
    g.set_job_id(sub.job_id());
    v1::JobSnapshot s;
    auto ctx = Ctx();
    ASSERT_TRUE(jobs_->GetJob(ctx.get(), g, &s).ok());
    if (s.points_done() > 0) break;
    std::this_thread::sleep_for(std::chrono::milliseconds(5));
  }
  v1::CancelJobRequest c;
  c.set_job_id(sub.job_id());
  v1::JobSnapshot snap;
  for (int k = 0; k < 2; ++k) {
    auto ctx = Ctx();
    ASSERT_TRUE(jobs_->CancelJob(ctx.get(), c, &snap).ok());
    EXPECT_TRUE(snap.cancel_requested() || snap.state() == v1::CANCELLED);
  }
  const auto snapshots = Watch(sub.job_id());
  ASSERT_FALSE(snapshots.empty());
  EXPECT_EQ(snapshots.back().state(), v1::CANCELLED);
  const auto r = Result(sub.job_id());
  EXPECT_EQ(r.result().verdict(), v1::VERDICT_UNSPECIFIED);
  EXPECT_GT(r.result().removed_volume_mm3(), 0);  // the partial removal is kept
  EXPECT_LT(r.job().points_done(), r.result().contact_points());
  auto ctx = Ctx();
  ASSERT_TRUE(jobs_->CancelJob(ctx.get(), c, &snap).ok());  // a finished job: no change
  EXPECT_EQ(snap.state(), v1::CANCELLED);
}

TEST_F(DaemonTest, QueueFullIsResourceExhaustedAndStoresNothing) {
  StartDaemon({}, 1, 2);
  v1::Job job = SmallJob(20, 80);
  job.mutable_cell()->mutable_wheel()->set_contact_model(v1::ELASTIC_LAYER);
  std::vector<std::string> accepted;
  grpc::Status refused;
  for (int k = 0; k < 8 && refused.ok(); ++k) {
    v1::SubmitProgramResponse resp;
    auto ctx = Ctx();
    refused = jobs_->SubmitProgram(ctx.get(), RequestOf(job), &resp);
    if (refused.ok()) accepted.push_back(resp.job_id());
  }
  EXPECT_EQ(refused.error_code(), grpc::StatusCode::RESOURCE_EXHAUSTED);
  EXPECT_NE(refused.error_message().find("queue is full"), std::string::npos);
  v1::ListJobsRequest list;
  v1::ListJobsResponse jobs;
  auto ctx = Ctx();
  ASSERT_TRUE(jobs_->ListJobs(ctx.get(), list, &jobs).ok());
  EXPECT_EQ(static_cast<size_t>(jobs.jobs_size()), accepted.size());
}

TEST_F(DaemonTest, ManyClientsAndWatchersLoseNothing) {
  StartDaemon({}, 2, 1000);
  // Each client has its own force, so each job's result is known from the offline reference.
  constexpr int kClients = 8, kJobsEach = 20, kWatchers = 16;
  std::vector<v1::SimulationResult> expected(kClients);
  for (int c = 0; c < kClients; ++c) expected[c] = Offline(SmallJob(10 + c, 24));
  std::vector<std::vector<std::string>> ids(kClients);
  std::atomic<int> watch_errors{0}, watched_to_end{0};
  std::atomic<bool> stop{false};
  std::vector<std::thread> threads;
  std::mutex ids_mu;
  std::vector<std::string> all_ids;
  for (int w = 0; w < kWatchers; ++w) {
    threads.emplace_back([&, w] {
      size_t next = w;
      while (!stop) {
        std::string id;
        {
          std::lock_guard lock(ids_mu);
          if (next < all_ids.size()) id = all_ids[next];
        }
        if (id.empty()) {
          std::this_thread::sleep_for(std::chrono::milliseconds(2));
          continue;
        }
        next += kWatchers;
        grpc::Status s;
        const auto snaps = Watch(id, &s);
        if (!s.ok() || snaps.empty() || snaps.back().state() != v1::SUCCEEDED) {
          ++watch_errors;
        } else {
          ++watched_to_end;
        }
      }
    });
  }
  std::vector<std::thread> clients;
  for (int c = 0; c < kClients; ++c) {
    clients.emplace_back([&, c] {
      auto stub = v1::JobService::NewStub(channel_);
      for (int k = 0; k < kJobsEach; ++k) {
        v1::SubmitProgramResponse resp;
        grpc::ClientContext ctx;
        const grpc::Status s = stub->SubmitProgram(&ctx, RequestOf(SmallJob(10 + c, 24)), &resp);
        ASSERT_TRUE(s.ok()) << s.error_message();
        ids[c].push_back(resp.job_id());
        std::lock_guard lock(ids_mu);
        all_ids.push_back(resp.job_id());
      }
    });
  }
  for (auto& t : clients) t.join();
  // Every job finishes with its client's expected result.
  for (int c = 0; c < kClients; ++c) {
    ASSERT_EQ(ids[c].size(), static_cast<size_t>(kJobsEach));
    for (const std::string& id : ids[c]) {
      std::vector<v1::JobSnapshot> snaps = Watch(id);
      ASSERT_FALSE(snaps.empty());
      ASSERT_EQ(snaps.back().state(), v1::SUCCEEDED) << id;
      const auto r = Result(id);
      EXPECT_EQ(r.result().verdict(), expected[c].verdict());
      EXPECT_NEAR(r.result().removed_volume_mm3(), expected[c].removed_volume_mm3(),
                  1e-9 * expected[c].removed_volume_mm3())
          << "client " << c << " job " << id;
    }
  }
  // Let the watchers reach the end of the list, then stop them.
  for (int k = 0; k < 2000 && watched_to_end + watch_errors < kClients * kJobsEach; ++k) {
    std::this_thread::sleep_for(std::chrono::milliseconds(5));
  }
  stop = true;
  for (auto& t : threads) t.join();
  EXPECT_EQ(watch_errors, 0);
  EXPECT_EQ(watched_to_end, kClients * kJobsEach);
  v1::ListJobsRequest list;
  list.set_page_size(1000);
  v1::ListJobsResponse jobs;
  auto ctx = Ctx();
  ASSERT_TRUE(jobs_->ListJobs(ctx.get(), list, &jobs).ok());
  EXPECT_EQ(jobs.jobs_size(), kClients * kJobsEach);
}

TEST_F(DaemonTest, GracefulShutdownWithOpenStreams) {
  StartDaemon({}, 1);
  v1::Job job = SmallJob(20, 80);
  job.mutable_cell()->mutable_wheel()->set_contact_model(v1::ELASTIC_LAYER);
  const auto running = Submit(RequestOf(job));
  const auto queued = Submit(RequestOf(job));
  std::vector<std::thread> watchers;
  std::vector<grpc::Status> statuses(4);
  for (int k = 0; k < 4; ++k) {
    watchers.emplace_back(
        [&, k] { Watch(k % 2 ? queued.job_id() : running.job_id(), &statuses[k]); });
  }
  for (int k = 0; k < 2000; ++k) {  // until the first job simulates
    if (daemon_->jobs().Snapshot(running.job_id()).points_done() > 0) break;
    std::this_thread::sleep_for(std::chrono::milliseconds(5));
  }
  daemon_->Shutdown();
  for (auto& t : watchers) t.join();
  daemon_.reset();  // closes the store
  for (const grpc::Status& s : statuses) {
    EXPECT_EQ(s.error_code(), grpc::StatusCode::UNAVAILABLE) << s.error_message();
  }
  // Both jobs are queued in the store again: they run after a restart.
  auto store = store::Store::Open(dir_);
  for (const std::string& id : {running.job_id(), queued.job_id()}) {
    const auto rec = store->GetJob(id);
    ASSERT_TRUE(rec);
    EXPECT_EQ(rec->state, store::JobState::kQueued) << id;
  }
  store.reset();
  StartDaemon({}, 1);
  for (const std::string& id : {running.job_id(), queued.job_id()}) {
    const auto snaps = Watch(id);
    ASSERT_FALSE(snaps.empty());
    EXPECT_EQ(snaps.back().state(), v1::SUCCEEDED) << id;
  }
}

TEST_F(DaemonTest, AJobTheDaemonDiedDuringFiveTimesIsFailedNotRunAgain) {
  // A job that crashes the daemon would be re-queued at every restart, forever. Two jobs left
  // "running" in the store as a kill -9 leaves them: one after its fifth attempt, which the
  // restarted daemon fails with the reason, and one after its first, which runs again.
  StartDaemon({}, 1);
  const auto poison = Submit(RequestOf(SmallJob()));
  const auto unlucky = Submit(RequestOf(SmallJob(20, 40)));
  daemon_->Shutdown();
  daemon_.reset();
  auto store = store::Store::Open(dir_);
  for (const auto& [id, runs] : {std::pair{poison.job_id(), 5}, {unlucky.job_id(), 1}}) {
    const auto before = store->GetJob(id);
    ASSERT_TRUE(before);
    if (before->state != store::JobState::kQueued) continue;  // it finished before the stop
    for (int k = before->attempts; k < runs; ++k) store->SetJobRunning(id);
  }
  const auto poisoned = store->GetJob(poison.job_id());
  store.reset();
  if (poisoned->state != store::JobState::kRunning) GTEST_SKIP() << "the job finished first";
  StartDaemon({}, 1);
  const auto snaps = Watch(poison.job_id());
  ASSERT_FALSE(snaps.empty());
  EXPECT_EQ(snaps.back().state(), v1::FAILED);
  const auto rec = daemon_->store().GetJob(poison.job_id());
  ASSERT_TRUE(rec);
  EXPECT_EQ(rec->error_code, "ABORTED");
  EXPECT_NE(rec->error_message.find("during each of its 5 attempts"), std::string::npos)
      << rec->error_message;
  EXPECT_EQ(Watch(unlucky.job_id()).back().state(), v1::SUCCEEDED);
}

TEST_F(DaemonTest, HealthCheckIsServing) {
  StartDaemon();
  // The standard health service answers for the server (service ""): SERVING (1).
  EXPECT_EQ(HealthStatus(channel_, ""), 1);
}

TEST_F(DaemonTest, LiveModeFollowsAReleasedProgramWithMeasuredForces) {
  StartDaemon();
  v1::Job job = SmallJob(20, 50);
  job.mutable_tolerance()->set_lower_mm(-1);
  job.mutable_tolerance()->set_upper_mm(1);
  const auto sub = Submit(RequestOf(job));
  Watch(sub.job_id());
  const v1::GetResultResponse planned = Result(sub.job_id());
  ASSERT_EQ(planned.result().verdict(), v1::PASS);
  auto live_stub = v1::LiveService::NewStub(channel_);
  v1::StartLiveRequest start;
  start.set_job_id(sub.job_id());
  v1::LiveState state;
  {
    auto ctx = Ctx();  // not released yet
    const grpc::Status s = live_stub->StartLive(ctx.get(), start, &state);
    EXPECT_EQ(s.error_code(), grpc::StatusCode::FAILED_PRECONDITION) << s.error_message();
    EXPECT_NE(s.error_message().find("not released"), std::string::npos) << s.error_message();
  }
  {
    v1::ReleaseProgramRequest rel;
    rel.set_job_id(sub.job_id());
    rel.set_program_sha256(sub.program_sha256());
    v1::ReleaseProgramResponse rr;
    auto ctx = Ctx();
    ASSERT_TRUE(releases_->ReleaseProgram(ctx.get(), rel, &rr).ok());
  }
  {
    auto ctx = Ctx();
    const grpc::Status s = live_stub->StartLive(ctx.get(), start, &state);
    ASSERT_TRUE(s.ok()) << s.error_message();
    EXPECT_TRUE(state.running());
  }
  std::vector<v1::LiveState> streamed;
  grpc::Status stream_status;
  std::thread watcher([&] {
    grpc::ClientContext ctx;
    v1::WatchCellRequest w;
    w.set_min_interval_ms(10);
    auto reader = live_stub->WatchCell(&ctx, w);
    v1::LiveState s;
    while (reader->Read(&s)) streamed.push_back(s);
    stream_status = reader->Finish();
  });
  // The cell runs the program with the force 10 % above plan; the samples carry the program's
  // timing (each point's dwell) whatever the rate they are published at.
  const service::WorkpieceInputs in = service::WorkpieceFromProto(job.workpiece(), {});
  const auto model = service::BuildModel(in);
  const auto plan = service::PrepareSimulation(job, *model, in.patches.size(), {});
  auto t = drivers::SampleClock::now();
  for (const sim::ContactPoint& cp : plan.points) {
    Eigen::Isometry3d X_WC = Eigen::Isometry3d::Identity();
    X_WC.linear() = cp.q_WC.toRotationMatrix();
    X_WC.translation() = cp.p_WC;
    const Eigen::Isometry3d X_BT = live::ToolPoseFor(live::CellCalibration{}, X_WC);
    t += std::chrono::duration_cast<drivers::SampleClock::duration>(
        std::chrono::duration<double>(cp.dwell_s));
    drivers::ForceSample f;
    f.normal_n = 1.1 * cp.force_n;
    f.received = t;
    sources_.PublishForce(f);
    drivers::PoseSample p;
    p.p_mm = X_BT.translation();
    p.q = Eigen::Quaterniond(X_BT.rotation());
    p.received = t;
    sources_.PublishPose(p);
    std::this_thread::sleep_for(std::chrono::microseconds(800));
  }
  std::this_thread::sleep_for(std::chrono::milliseconds(50));
  v1::StopLiveRequest stop;
  {
    auto ctx = Ctx();
    ASSERT_TRUE(live_stub->StopLive(ctx.get(), stop, &state).ok());
  }
  watcher.join();
  EXPECT_FALSE(state.running());
  EXPECT_GT(state.updates(), plan.points.size() / 2);
  // Hammann, alpha = 1: 10 % more force grinds 10 % more (the first sample has no dwell).
  EXPECT_NEAR(state.removed_volume_mm3() / planned.result().removed_volume_mm3(), 1.1, 0.03);
  ASSERT_GE(state.alerts_size(), 1);
  EXPECT_EQ(state.alerts(0).kind(), "force");
  EXPECT_TRUE(stream_status.ok()) << stream_status.error_message();
  ASSERT_GE(streamed.size(), 2u);
  EXPECT_TRUE(streamed.front().running());
  EXPECT_FALSE(streamed.back().running());
  for (size_t k = 1; k < streamed.size(); ++k) {
    EXPECT_GE(streamed[k].updates(), streamed[k - 1].updates());
  }
  // The as-ground record is stored beside the job.
  const auto d = daemon_->store().ReadArtefact(sub.job_id(), "as_ground_d.f32");
  ASSERT_TRUE(d);
  EXPECT_EQ(d->size(), model->size() * sizeof(float));
  const auto csv = daemon_->store().ReadArtefact(sub.job_id(), "live.csv");
  ASSERT_TRUE(csv);
  EXPECT_EQ(static_cast<uint64_t>(std::count(csv->begin(), csv->end(), '\n')), state.updates() + 1);
}

namespace plc {

namespace mb = drivers::modbus;
using mb::testing::TestClient;
using mb::testing::WaitUntil;

// The register numbers as docs/PROTOCOLS.md gives them (0-based holding registers), written out
// here rather than taken from the server's header.
constexpr int kStatus = 1, kJobState = 2, kAckSeq = 3, kErrorCode = 4, kJobNumber = 6;
constexpr int kRemovedVolume = 12, kMaxUndercut = 14, kMaxGouge = 16, kVerdict = 18;
constexpr int kProgramNumber = 36, kPlcHeartbeat = 100, kCommand = 101, kReqSeq = 102;
constexpr int kCmdProgram = 103, kCmdJob = 105;
constexpr uint16_t kResultValid = 1u << 2, kReleased = 1u << 8, kStale = 1u << 9;
constexpr uint16_t kValidate = 1, kRelease = 2, kCancel = 3;

uint32_t U32(const std::vector<uint16_t>& r, int a) { return (uint32_t{r[a]} << 16) | r[a + 1]; }
int32_t I32(const std::vector<uint16_t>& r, int a) { return static_cast<int32_t>(U32(r, a)); }
float F32(const std::vector<uint16_t>& r, int a) {
  const uint32_t bits = U32(r, a);
  float f;
  std::memcpy(&f, &bits, sizeof f);
  return f;
}

// The PLC: one client for commands, a heartbeat on its own connection every 20 ms.
class Plc {
 public:
  explicit Plc(int port) : client_(port), port_(port) {}
  ~Plc() { StopHeartbeat(); }
  void StartHeartbeat() {
    beating_ = true;
    beat_ = std::thread([this] {
      TestClient c(port_);
      uint16_t n = 0;
      while (beating_) {
        c.Write(kPlcHeartbeat, {++n});
        std::this_thread::sleep_for(std::chrono::milliseconds(20));
      }
    });
  }
  void StopHeartbeat() {
    beating_ = false;
    if (beat_.joinable()) beat_.join();
  }
  std::vector<uint16_t> Read() { return client_.Read(0, 107); }
  // Parameters, then the new request sequence; returns the registers once it is acknowledged.
  std::vector<uint16_t> Command(uint16_t command, uint32_t program = 0, uint32_t job = 0) {
    ++seq_;
    EXPECT_TRUE(client_.Write(kCommand, {command}));
    EXPECT_TRUE(client_.Write(kCmdProgram,
                              {static_cast<uint16_t>(program >> 16), static_cast<uint16_t>(program),
                               static_cast<uint16_t>(job >> 16), static_cast<uint16_t>(job)}));
    EXPECT_TRUE(client_.Write(kReqSeq, {seq_}));
    std::vector<uint16_t> r;
    EXPECT_TRUE(WaitUntil(
        [&] {
          r = Read();
          return r.size() == 107 && r[kAckSeq] == seq_;
        },
        std::chrono::seconds(30)))
        << "command " << command << " not acknowledged";
    return r;
  }
  // Waits until the shown job has a result (the job finished).
  std::vector<uint16_t> AwaitResult() {
    std::vector<uint16_t> r;
    EXPECT_TRUE(WaitUntil(
        [&] {
          r = Read();
          return r.size() == 107 && (r[kStatus] & kResultValid) != 0;
        },
        std::chrono::seconds(60)));
    return r;
  }

 private:
  TestClient client_;
  int port_;
  uint16_t seq_ = 0;
  std::atomic<bool> beating_{false};
  std::thread beat_;
};

}  // namespace plc

TEST_F(DaemonTest, PlcValidatesAndReleasesStoredProgramsOverModbus) {
  namespace mb = drivers::modbus;
  mb::HandshakeServerConfig plc_config;
  plc_config.port = 0;
  plc_config.heartbeat_period = std::chrono::milliseconds(20);
  plc_config.plc_heartbeat_period = std::chrono::milliseconds(50);
  plc_config.plc_stale_periods = 3;
  StartDaemon({}, 2, 64, plc_config);

  v1::Job pass_job = SmallJob(5);
  pass_job.mutable_tolerance()->set_lower_mm(-1);
  pass_job.mutable_tolerance()->set_upper_mm(1);
  auto put = [&](uint32_t number, const v1::Job& job, v1::PlcProgram* out = nullptr) {
    v1::PutPlcProgramRequest req;
    req.set_number(number);
    *req.mutable_submit() = RequestOf(job);
    v1::PlcProgram resp;
    auto ctx = Ctx();
    const grpc::Status s = plc_programs_->PutPlcProgram(ctx.get(), req, &resp);
    if (out) *out = resp;
    return s;
  };
  v1::PlcProgram stored;
  ASSERT_TRUE(put(7, pass_job, &stored).ok());
  EXPECT_EQ(stored.number(), 7u);
  EXPECT_EQ(stored.program_sha256().size(), 64u);
  ASSERT_TRUE(put(8, SmallJob()).ok());  // 0.2 mm allowance against +-0.02 mm: REJECTED
  // A program that SubmitProgram would refuse is refused here, naming the field under submit.
  v1::Job bad = SmallJob();
  bad.mutable_program()->mutable_paths(0)->mutable_points(0)->set_feed_mm_per_s(std::nan(""));
  grpc::Status s = put(9, bad);
  EXPECT_EQ(s.error_code(), grpc::StatusCode::INVALID_ARGUMENT);
  EXPECT_NE(s.error_message().find("submit.program.paths[0].points[0]"), std::string::npos)
      << s.error_message();
  EXPECT_EQ(put(0, pass_job).error_code(), grpc::StatusCode::INVALID_ARGUMENT);

  v1::GetLinkStatusRequest lreq;
  v1::LinkStatus lstatus;
  {
    auto ctx = Ctx();
    ASSERT_TRUE(releases_->GetLinkStatus(ctx.get(), lreq, &lstatus).ok());
  }
  ASSERT_TRUE(lstatus.has_plc());
  const int port = static_cast<int>(lstatus.plc().counters().at("port"));
  ASSERT_GT(port, 0);

  plc::Plc p(port);
  p.StartHeartbeat();
  ASSERT_TRUE(plc::WaitUntil([&] { return (p.Read().at(plc::kStatus) & plc::kStale) == 0; }));

  // An unknown program: NOT FOUND (4), and no job.
  auto r = p.Command(plc::kValidate, 99);
  EXPECT_EQ(r[plc::kErrorCode], 4);

  // The passing program: a job, whose result the registers show as GetResult has it.
  r = p.Command(plc::kValidate, 7);
  ASSERT_EQ(r[plc::kErrorCode], 0);
  const uint32_t pass_number = plc::U32(r, plc::kJobNumber);
  EXPECT_EQ(plc::U32(r, plc::kProgramNumber), 7u);
  r = p.AwaitResult();
  EXPECT_EQ(plc::U32(r, plc::kJobNumber), pass_number);
  EXPECT_EQ(r[plc::kJobState], 5);  // SUCCEEDED
  EXPECT_EQ(r[plc::kVerdict], 1);   // PASS
  v1::ListJobsRequest lj;
  v1::ListJobsResponse jobs;
  {
    auto ctx = Ctx();
    ASSERT_TRUE(jobs_->ListJobs(ctx.get(), lj, &jobs).ok());
  }
  ASSERT_EQ(jobs.jobs_size(), 1);
  const v1::JobSnapshot pass = jobs.jobs(0);
  EXPECT_EQ(pass.plc_job_number(), pass_number);
  EXPECT_EQ(pass.plc_program_number(), 7u);
  EXPECT_EQ(pass.submitted_by(), "plc");
  EXPECT_EQ(pass.program_sha256(), stored.program_sha256());
  const v1::SimulationResult pass_result = Result(pass.job_id()).result();
  EXPECT_EQ(plc::F32(r, plc::kRemovedVolume), static_cast<float>(pass_result.removed_volume_mm3()));
  EXPECT_GT(pass_result.removed_volume_mm3(), 0);
  EXPECT_EQ(plc::I32(r, plc::kMaxUndercut), 0);  // inside +-1 mm
  EXPECT_EQ(plc::I32(r, plc::kMaxGouge), 0);

  // The rejected program: undercut in µm as the result's max error over the band says.
  r = p.Command(plc::kValidate, 8);
  ASSERT_EQ(r[plc::kErrorCode], 0);
  const uint32_t reject_number = plc::U32(r, plc::kJobNumber);
  EXPECT_EQ(reject_number, pass_number + 1);
  r = p.AwaitResult();
  EXPECT_EQ(r[plc::kVerdict], 2);  // REJECTED
  {
    auto ctx = Ctx();
    jobs.Clear();
    ASSERT_TRUE(jobs_->ListJobs(ctx.get(), lj, &jobs).ok());
  }
  const v1::SimulationResult reject_result = Result(jobs.jobs(0).job_id()).result();
  const double undercut_um = (reject_result.error().max_mm() - reject_result.upper_mm()) * 1000;
  ASSERT_GT(undercut_um, 100);  // the plate keeps most of its 0.2 mm
  EXPECT_EQ(plc::I32(r, plc::kMaxUndercut), static_cast<int32_t>(std::lround(undercut_um)));

  // Releasing the REJECTED job is refused (3) and audited; the PASS job is released.
  r = p.Command(plc::kRelease, 0, reject_number);
  EXPECT_EQ(r[plc::kErrorCode], 3);
  EXPECT_EQ(link_->received_count(), 0u);
  r = p.Command(plc::kRelease, 0, pass_number);
  ASSERT_EQ(r[plc::kErrorCode], 0);
  EXPECT_NE(r[plc::kStatus] & plc::kReleased, 0);
  ASSERT_EQ(link_->received_count(), 1u);
  EXPECT_EQ(link_->received()[0].program_sha256, stored.program_sha256());
  v1::ListAuditResponse audit;
  {
    auto ctx = Ctx();
    ASSERT_TRUE(releases_->ListAudit(ctx.get(), v1::ListAuditRequest(), &audit).ok());
  }
  ASSERT_EQ(audit.entries_size(), 2);
  EXPECT_EQ(audit.entries(0).outcome(), "refused");
  EXPECT_EQ(audit.entries(0).who(), "plc");
  EXPECT_NE(audit.entries(0).reason().find("REJECTED"), std::string::npos);
  EXPECT_EQ(audit.entries(1).outcome(), "released");
  EXPECT_EQ(audit.entries(1).who(), "plc");
  EXPECT_EQ(audit.entries(1).job_id(), pass.job_id());
  EXPECT_NE(audit.entries(1).peer().find("modbus"), std::string::npos);
  EXPECT_TRUE(Result(pass.job_id()).job().released());

  // An unknown job number is NOT FOUND; a finished job's cancel is acknowledged (idempotent).
  EXPECT_EQ(p.Command(plc::kRelease, 0, 12345)[plc::kErrorCode], 4);
  EXPECT_EQ(p.Command(plc::kCancel, 0, pass_number)[plc::kErrorCode], 0);

  // Without the PLC's heartbeat, releases are refused (2) before the gate is asked.
  p.StopHeartbeat();
  ASSERT_TRUE(plc::WaitUntil([&] { return (p.Read().at(plc::kStatus) & plc::kStale) != 0; }));
  EXPECT_EQ(p.Command(plc::kRelease, 0, pass_number)[plc::kErrorCode], 2);
  EXPECT_EQ(link_->received_count(), 1u);
  {
    auto ctx = Ctx();
    audit.Clear();
    ASSERT_TRUE(releases_->ListAudit(ctx.get(), v1::ListAuditRequest(), &audit).ok());
  }
  ASSERT_EQ(audit.entries_size(), 3);  // that refusal is audited too
  EXPECT_EQ(audit.entries(2).outcome(), "refused");
  EXPECT_EQ(audit.entries(2).job_id(), pass.job_id());
  EXPECT_NE(audit.entries(2).reason().find("heartbeat"), std::string::npos);
}

}  // namespace
}  // namespace surfgrind::daemon
