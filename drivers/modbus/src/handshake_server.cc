#include "surfgrind/drivers/modbus/handshake_server.h"

#include <arpa/inet.h>
#include <fcntl.h>
#include <modbus/modbus.h>
#include <netinet/in.h>
#include <spdlog/spdlog.h>
#include <sys/select.h>
#include <sys/socket.h>
#include <unistd.h>

#include <algorithm>
#include <array>
#include <cerrno>
#include <cstring>
#include <exception>
#include <vector>

#include "surfgrind/drivers/modbus/bus_error.h"

namespace surfgrind::drivers::modbus {
namespace {

using Clock = std::chrono::steady_clock;
using std::chrono::milliseconds;

// MBAP header: transaction id (2), protocol id (2, always 0), length (2, of what follows),
// unit id (1); the PDU (function code first) follows. A TCP ADU is at most 260 bytes.
constexpr int kMbapLength = 7;
constexpr int kMaxAdu = MODBUS_TCP_MAX_ADU_LENGTH;

int Be16(const std::uint8_t* p) { return (p[0] << 8) | p[1]; }

[[noreturn]] void FailConfig(const std::string& field, const std::string& why) {
  throw BusError(BusErrorCode::kInvalidConfig, "modbus_server." + field + ": " + why);
}

void CheckMs(const std::string& field, milliseconds value, long min, long max) {
  if (value.count() < min || value.count() > max) {
    FailConfig(field, std::to_string(value.count()) + " ms is outside " + std::to_string(min) +
                          ".." + std::to_string(max) + " ms");
  }
}

// The PDU length a function code needs, from the bytes received so far; -1 when any length is
// acceptable to us (libmodbus answers unknown functions with ILLEGAL FUNCTION), -2 when the PDU
// is too short to hold its own byte count.
int ExpectedPduLength(const std::uint8_t* pdu, int pdu_len) {
  switch (pdu[0]) {
    case MODBUS_FC_READ_COILS:
    case MODBUS_FC_READ_DISCRETE_INPUTS:
    case MODBUS_FC_READ_HOLDING_REGISTERS:
    case MODBUS_FC_READ_INPUT_REGISTERS:
    case MODBUS_FC_WRITE_SINGLE_COIL:
    case MODBUS_FC_WRITE_SINGLE_REGISTER:
      return 5;
    case MODBUS_FC_WRITE_MULTIPLE_COILS:
    case MODBUS_FC_WRITE_MULTIPLE_REGISTERS:
      return pdu_len < 6 ? -2 : 6 + pdu[5];
    case MODBUS_FC_MASK_WRITE_REGISTER:
      return 7;
    case MODBUS_FC_WRITE_AND_READ_REGISTERS:
      return pdu_len < 10 ? -2 : 10 + pdu[9];
    case MODBUS_FC_READ_EXCEPTION_STATUS:
    case MODBUS_FC_REPORT_SLAVE_ID:
      return 1;
    default:
      return -1;
  }
}

struct Client {
  int fd = -1;
  std::array<std::uint8_t, kMaxAdu> buf{};
  int len = 0;
  std::optional<Clock::time_point> frame_started;  // the first byte of an incomplete frame
  Clock::time_point last_activity;
  std::string peer;
};

std::string PeerName(int fd) {
  sockaddr_in addr{};
  socklen_t len = sizeof(addr);
  if (getpeername(fd, reinterpret_cast<sockaddr*>(&addr), &len) != 0) return "?";
  char ip[INET_ADDRSTRLEN] = {};
  inet_ntop(AF_INET, &addr.sin_addr, ip, sizeof(ip));
  return std::string(ip) + ":" + std::to_string(ntohs(addr.sin_port));
}

struct PendingCommand {
  Command command = Command::kNone;
  std::uint16_t raw_command = 0;
  std::uint16_t seq = 0;
  std::uint32_t program_id = 0;
  std::uint32_t job_id = 0;
};

}  // namespace

const char* CommandErrorName(CommandError error) {
  switch (error) {
    case CommandError::kNone:
      return "none";
    case CommandError::kUnknownCommand:
      return "unknown-command";
    case CommandError::kPlcHeartbeatStale:
      return "plc-heartbeat-stale";
    case CommandError::kRefused:
      return "refused";
    case CommandError::kNotFound:
      return "not-found";
    case CommandError::kInvalidArgument:
      return "invalid-argument";
    case CommandError::kUnavailable:
      return "unavailable";
    case CommandError::kInternal:
      return "internal";
  }
  return "unknown";
}

void HandshakeServerConfig::Validate() const {
  in_addr addr{};
  if (inet_pton(AF_INET, bind_address.c_str(), &addr) != 1) {
    FailConfig("bind_address", "'" + bind_address + "' is not an IPv4 address");
  }
  if (port < 0 || port > 65535) FailConfig("port", std::to_string(port) + " is outside 0..65535");
  if (max_clients < 1 || max_clients > 64) {
    FailConfig("max_clients", std::to_string(max_clients) + " is outside 1..64");
  }
  CheckMs("heartbeat_period", heartbeat_period, 10, 10000);
  CheckMs("plc_heartbeat_period", plc_heartbeat_period, 10, 10000);
  if (plc_stale_periods < 1 || plc_stale_periods > 100) {
    FailConfig("plc_stale_periods", std::to_string(plc_stale_periods) + " is outside 1..100");
  }
  CheckMs("frame_timeout", frame_timeout, 10, 60000);
  if (idle_timeout.count() != 0) CheckMs("idle_timeout", idle_timeout, 100, 86400000);
}

class HandshakeServer::Impl {
 public:
  Impl(HandshakeServerConfig config, HandshakeHandler& handler)
      : config_(std::move(config)), handler_(handler) {
    mb_ = modbus_mapping_new(0, 0, hreg::kCount, 0);
    if (mb_ == nullptr) throw std::bad_alloc();
    last_plc_heartbeat_ = mb_->tab_registers[hreg::kPlcHeartbeat];
    last_dispatched_seq_ = mb_->tab_registers[hreg::kReqSeq];
  }
  ~Impl() {
    Stop();
    modbus_mapping_free(mb_);
  }

  void Start();
  void Stop();
  HandshakeStatus status() const;
  int port() const {
    const std::lock_guard lock(mu_);
    return port_;
  }

  void PublishJob(const JobSnapshot& job) {
    const std::lock_guard lock(mu_);
    job_ = job;
  }
  void PublishCellFlags(const CellFlags& flags) {
    const std::lock_guard lock(mu_);
    flags_ = flags;
  }
  void PublishPose(const PoseSample& pose) {
    const std::lock_guard lock(mu_);
    pose_ = pose;
  }
  void PublishForce(const ForceSample& force, const Eigen::Vector3d& torque_nm,
                    std::uint32_t counter) {
    const std::lock_guard lock(mu_);
    force_ = force;
    torque_nm_ = torque_nm;
    force_counter_ = counter;
  }

 private:
  void IoLoop();
  void WorkerLoop();
  CommandResult Execute(const PendingCommand& cmd);

  void Accept(Clock::time_point now);
  // Reads what the client sent and answers every complete frame; false: drop the client.
  bool Serve(Client& client, Clock::time_point now);
  bool HandleFrame(Client& client, const std::uint8_t* frame, int length, Clock::time_point now);
  void Drop(std::size_t index, const char* why);
  void CopyImageIntoMapping();
  // Looks at what the PLC wrote: its heartbeat and a new req_seq (I/O thread only).
  void ObservePlcRegisters(Clock::time_point now);
  void Wake();

  bool PlcStaleLocked(Clock::time_point now) const {
    return !plc_last_change_ ||
           now - *plc_last_change_ > config_.plc_heartbeat_period * config_.plc_stale_periods;
  }
  void BuildImageLocked(Clock::time_point now, std::uint16_t* regs) const;

  const HandshakeServerConfig config_;
  HandshakeHandler& handler_;

  // Owned by the I/O thread while it runs (and by Start/Stop otherwise).
  modbus_t* ctx_ = nullptr;
  modbus_mapping_t* mb_ = nullptr;
  int listen_fd_ = -1;
  int wake_fds_[2] = {-1, -1};
  std::vector<Client> clients_;
  std::uint16_t last_plc_heartbeat_ = 0;
  std::uint16_t last_dispatched_seq_ = 0;
  Clock::time_point next_heartbeat_;
  std::thread io_thread_;
  std::thread worker_thread_;
  std::atomic<bool> stop_io_{false};

  // The shadow of the read-only registers and everything shared between threads.
  mutable std::mutex mu_;
  std::condition_variable worker_cv_;
  bool started_ = false;
  bool stop_worker_ = false;
  std::optional<PendingCommand> pending_;
  bool busy_ = false;  // a command is pending or running
  int port_ = 0;
  std::uint16_t heartbeat_ = 0;
  std::uint16_t ack_seq_ = 0;
  CommandError error_ = CommandError::kNone;
  Command ack_command_ = Command::kNone;
  JobSnapshot job_;
  CellFlags flags_;
  PoseSample pose_;
  ForceSample force_;
  Eigen::Vector3d torque_nm_ = Eigen::Vector3d::Zero();
  std::uint32_t force_counter_ = 0;
  std::optional<Clock::time_point> plc_last_change_;
  int client_count_ = 0;
  HandshakeStatus counters_;  // only the counters are used
};

void HandshakeServer::Impl::Start() {
  config_.Validate();
  {
    const std::lock_guard lock(mu_);
    if (started_) throw BusError(BusErrorCode::kRefused, "modbus_server: already started");
  }
  // modbus_new_tcp takes NULL for "every interface".
  const bool any = config_.bind_address == "0.0.0.0";
  ctx_ = modbus_new_tcp(any ? nullptr : config_.bind_address.c_str(), config_.port);
  if (ctx_ == nullptr) {
    throw BusError(BusErrorCode::kUnavailable,
                   std::string("modbus_server: modbus_new_tcp: ") + modbus_strerror(errno));
  }
  // No recovery: with LINK or PROTOCOL a server would sleep and flush inside the loop (#862).
  modbus_set_error_recovery(ctx_, MODBUS_ERROR_RECOVERY_NONE);
  listen_fd_ = modbus_tcp_listen(ctx_, config_.max_clients);
  if (listen_fd_ < 0) {
    const int err = errno;
    modbus_free(ctx_);
    ctx_ = nullptr;
    throw BusError(BusErrorCode::kUnavailable,
                   "modbus_server: cannot listen on " + config_.bind_address + ":" +
                       std::to_string(config_.port) + ": " + std::strerror(err));
  }
  fcntl(listen_fd_, F_SETFL, fcntl(listen_fd_, F_GETFL) | O_NONBLOCK);
  fcntl(listen_fd_, F_SETFD, FD_CLOEXEC);
  sockaddr_in addr{};
  socklen_t len = sizeof(addr);
  getsockname(listen_fd_, reinterpret_cast<sockaddr*>(&addr), &len);
  if (pipe2(wake_fds_, O_NONBLOCK | O_CLOEXEC) != 0) {
    const int err = errno;
    close(listen_fd_);
    modbus_free(ctx_);
    ctx_ = nullptr;
    throw BusError(BusErrorCode::kUnavailable,
                   std::string("modbus_server: pipe: ") + std::strerror(err));
  }
  {
    const std::lock_guard lock(mu_);
    started_ = true;
    stop_worker_ = false;
    port_ = ntohs(addr.sin_port);
    // A stale PLC until it shows otherwise: a restart must not inherit an old "fresh".
    plc_last_change_.reset();
  }
  last_plc_heartbeat_ = mb_->tab_registers[hreg::kPlcHeartbeat];
  stop_io_ = false;
  next_heartbeat_ = Clock::now() + config_.heartbeat_period;
  worker_thread_ = std::thread([this] { WorkerLoop(); });
  io_thread_ = std::thread([this] { IoLoop(); });
  spdlog::info("modbus_server: listening on {}:{}", config_.bind_address, port());
}

void HandshakeServer::Impl::Stop() {
  if (!io_thread_.joinable()) return;
  stop_io_ = true;
  Wake();
  io_thread_.join();
  {
    const std::lock_guard lock(mu_);
    stop_worker_ = true;
  }
  worker_cv_.notify_all();
  worker_thread_.join();
  for (Client& c : clients_) close(c.fd);
  clients_.clear();
  close(listen_fd_);
  listen_fd_ = -1;
  close(wake_fds_[0]);
  close(wake_fds_[1]);
  wake_fds_[0] = wake_fds_[1] = -1;
  modbus_free(ctx_);  // does not close sockets: they were all closed above
  ctx_ = nullptr;
  const std::lock_guard lock(mu_);
  started_ = false;
  client_count_ = 0;
  // A command dispatched but not yet run is dropped; the PLC sees ack_seq != req_seq and the
  // next Start() dispatches it again.
  if (pending_) {
    last_dispatched_seq_ = ack_seq_;
    pending_.reset();
  }
  busy_ = false;
}

void HandshakeServer::Impl::Wake() {
  if (wake_fds_[1] >= 0) {
    const std::uint8_t b = 1;
    [[maybe_unused]] const ssize_t n = write(wake_fds_[1], &b, 1);  // full pipe: already woken
  }
}

void HandshakeServer::Impl::IoLoop() {
  while (!stop_io_) {
    Clock::time_point now = Clock::now();
    if (now >= next_heartbeat_) {
      const std::lock_guard lock(mu_);
      ++heartbeat_;
      next_heartbeat_ += config_.heartbeat_period;
      // After a long stall, count on from now rather than catching up in a burst.
      if (next_heartbeat_ <= now) next_heartbeat_ = now + config_.heartbeat_period;
    }
    ObservePlcRegisters(now);

    // Deadlines: a frame started must be finished, a silent client goes after idle_timeout.
    Clock::time_point wake_at = next_heartbeat_;
    for (std::size_t i = clients_.size(); i-- > 0;) {
      Client& c = clients_[i];
      if (c.frame_started && now - *c.frame_started > config_.frame_timeout) {
        Drop(i, "an incomplete frame passed the frame timeout");
        continue;
      }
      if (config_.idle_timeout.count() > 0 && now - c.last_activity > config_.idle_timeout) {
        Drop(i, "idle timeout");
        continue;
      }
      if (c.frame_started) wake_at = std::min(wake_at, *c.frame_started + config_.frame_timeout);
      if (config_.idle_timeout.count() > 0) {
        wake_at = std::min(wake_at, c.last_activity + config_.idle_timeout);
      }
    }
    {
      // Wake up when the PLC heartbeat would turn stale, so the status bit turns on time.
      const std::lock_guard lock(mu_);
      if (plc_last_change_) {
        const auto stale_at = *plc_last_change_ +
                              config_.plc_heartbeat_period * config_.plc_stale_periods +
                              milliseconds(1);
        if (stale_at > now) wake_at = std::min(wake_at, stale_at);
      }
    }

    fd_set readable;
    FD_ZERO(&readable);
    FD_SET(listen_fd_, &readable);
    FD_SET(wake_fds_[0], &readable);
    int max_fd = std::max(listen_fd_, wake_fds_[0]);
    for (const Client& c : clients_) {
      FD_SET(c.fd, &readable);
      max_fd = std::max(max_fd, c.fd);
    }
    const auto wait = std::max(Clock::duration::zero(), wake_at - now);
    const auto wait_us = std::chrono::duration_cast<std::chrono::microseconds>(wait).count() + 1;
    timeval tv{static_cast<time_t>(wait_us / 1000000), static_cast<suseconds_t>(wait_us % 1000000)};
    const int rc = select(max_fd + 1, &readable, nullptr, nullptr, &tv);
    if (rc < 0) {
      if (errno == EINTR) continue;
      spdlog::error("modbus_server: select: {}", std::strerror(errno));
      std::this_thread::sleep_for(milliseconds(10));  // never spin on a persistent error
      continue;
    }
    now = Clock::now();
    if (FD_ISSET(wake_fds_[0], &readable)) {
      std::uint8_t drain[64];
      while (read(wake_fds_[0], drain, sizeof(drain)) > 0) {
      }
    }
    // Serve existing clients before accepting, so the indices stay valid while iterating.
    for (std::size_t i = clients_.size(); i-- > 0;) {
      if (FD_ISSET(clients_[i].fd, &readable) && !Serve(clients_[i], now)) {
        Drop(i, "closed or malformed");
      }
    }
    if (FD_ISSET(listen_fd_, &readable)) Accept(now);
  }
}

void HandshakeServer::Impl::Accept(Clock::time_point now) {
  while (true) {
    const int fd = accept4(listen_fd_, nullptr, nullptr, SOCK_NONBLOCK | SOCK_CLOEXEC);
    if (fd < 0) return;  // EAGAIN: no more; other errors: the client has gone already
    const std::lock_guard lock(mu_);
    ++counters_.clients_accepted;
    if (static_cast<int>(clients_.size()) >= config_.max_clients || fd >= FD_SETSIZE) {
      spdlog::warn("modbus_server: refusing {}: {} clients already", PeerName(fd), clients_.size());
      ++counters_.clients_dropped;
      close(fd);
      continue;
    }
    Client c;
    c.fd = fd;
    c.last_activity = now;
    c.peer = PeerName(fd);
    spdlog::info("modbus_server: client {} connected", c.peer);
    clients_.push_back(std::move(c));
    client_count_ = static_cast<int>(clients_.size());
  }
}

void HandshakeServer::Impl::Drop(std::size_t index, const char* why) {
  spdlog::info("modbus_server: dropping client {}: {}", clients_[index].peer, why);
  const int fd = clients_[index].fd;
  clients_.erase(clients_.begin() + static_cast<std::ptrdiff_t>(index));
  {
    // Counted before the close, so the status shows the drop by the time the peer sees it.
    const std::lock_guard lock(mu_);
    ++counters_.clients_dropped;
    client_count_ = static_cast<int>(clients_.size());
  }
  close(fd);
}

bool HandshakeServer::Impl::Serve(Client& client, Clock::time_point now) {
  // Read what is there without blocking; a frame is answered only once it is complete, so a
  // client that trickles bytes costs the others nothing (modbus_receive would block on it).
  const ssize_t n = recv(client.fd, client.buf.data() + client.len,
                         client.buf.size() - static_cast<std::size_t>(client.len), 0);
  if (n == 0) return false;
  if (n < 0) return errno == EAGAIN || errno == EWOULDBLOCK || errno == EINTR;
  if (client.len == 0) client.frame_started = now;
  client.len += static_cast<int>(n);
  client.last_activity = now;
  while (client.len >= 6) {
    const std::uint8_t* b = client.buf.data();
    if (Be16(b + 2) != 0) {
      spdlog::warn("modbus_server: {}: protocol id {} is not 0 (Modbus)", client.peer, Be16(b + 2));
      return false;
    }
    const int length = Be16(b + 4);  // unit id + PDU
    if (length < 2 || 6 + length > kMaxAdu) {
      spdlog::warn("modbus_server: {}: MBAP length {} is outside 2..{}", client.peer, length,
                   kMaxAdu - 6);
      return false;
    }
    const int total = 6 + length;
    if (client.len < total) break;
    if (!HandleFrame(client, b, total, now)) return false;
    client.len -= total;
    std::memmove(client.buf.data(), client.buf.data() + total,
                 static_cast<std::size_t>(client.len));
  }
  if (client.len == 0) {
    client.frame_started.reset();
  } else if (!client.frame_started) {
    client.frame_started = now;
  }
  return true;
}

bool HandshakeServer::Impl::HandleFrame(Client& client, const std::uint8_t* frame, int length,
                                        Clock::time_point now) {
  CopyImageIntoMapping();
  modbus_set_socket(ctx_, client.fd);
  const std::uint8_t* pdu = frame + kMbapLength;
  const int pdu_len = length - kMbapLength;
  const int fc = pdu[0];

  // libmodbus's modbus_receive would have sized the frame from its function code; we framed it
  // by the MBAP length, so check that both agree before modbus_reply reads the PDU.
  const int expected = ExpectedPduLength(pdu, pdu_len);
  int exception = 0;
  bool read_only = false;
  if (expected == -2 || (expected >= 0 && expected != pdu_len) ||
      (fc == MODBUS_FC_WRITE_MULTIPLE_REGISTERS && pdu[5] != 2 * Be16(pdu + 3)) ||
      (fc == MODBUS_FC_WRITE_AND_READ_REGISTERS && pdu[9] != 2 * Be16(pdu + 7))) {
    exception = MODBUS_EXCEPTION_ILLEGAL_DATA_VALUE;
  } else {
    // The register range each function writes, if any; only the P->D block may be written.
    int write_addr = -1;
    int write_count = 0;
    if (fc == MODBUS_FC_WRITE_SINGLE_REGISTER || fc == MODBUS_FC_MASK_WRITE_REGISTER) {
      write_addr = Be16(pdu + 1);
      write_count = 1;
    } else if (fc == MODBUS_FC_WRITE_MULTIPLE_REGISTERS) {
      write_addr = Be16(pdu + 1);
      write_count = Be16(pdu + 3);
    } else if (fc == MODBUS_FC_WRITE_AND_READ_REGISTERS) {
      write_addr = Be16(pdu + 5);
      write_count = Be16(pdu + 7);
    }
    if (write_addr >= 0 && write_count >= 1 &&
        (write_addr < hreg::kReadOnlyEnd || write_addr + write_count > hreg::kCount)) {
      exception = MODBUS_EXCEPTION_ILLEGAL_DATA_ADDRESS;
      read_only = write_addr < hreg::kReadOnlyEnd;
    }
  }

  int rc = 0;
  if (exception != 0) {
    rc = modbus_reply_exception(ctx_, frame, static_cast<unsigned>(exception));
  } else {
    rc = modbus_reply(ctx_, frame, length, mb_);
  }
  {
    const std::lock_guard lock(mu_);
    ++counters_.requests;
    if (exception != 0) ++counters_.exceptions;
    if (read_only) ++counters_.read_only_rejects;
  }
  if (rc < 0) {
    spdlog::warn("modbus_server: {}: reply failed: {}", client.peer, modbus_strerror(errno));
    return false;
  }
  if (exception == 0) ObservePlcRegisters(now);
  return true;
}

void HandshakeServer::Impl::CopyImageIntoMapping() {
  std::array<std::uint16_t, hreg::kReadOnlyEnd> image{};
  {
    const std::lock_guard lock(mu_);
    BuildImageLocked(Clock::now(), image.data());
  }
  std::copy(image.begin(), image.end(), mb_->tab_registers);
}

void HandshakeServer::Impl::BuildImageLocked(Clock::time_point now, std::uint16_t* r) const {
  const WordOrder o = config_.word_order;
  const bool stale = PlcStaleLocked(now);
  std::uint16_t status = 0;
  if (!busy_ && !flags_.fault) status |= kStatusReady;
  if (busy_) status |= kStatusBusy;
  if (job_.verdict != Verdict::kNone) status |= kStatusResultValid;
  if (job_.verdict == Verdict::kPass) status |= kStatusResultPass;
  if (flags_.fault) status |= kStatusFault;
  if (flags_.can_ok) status |= kStatusCanOk;
  if (flags_.robot_link_ok) status |= kStatusRobotLinkOk;
  if (!stale && !flags_.fault) status |= kStatusReleaseArmed;
  if (job_.released) status |= kStatusReleased;
  if (stale) status |= kStatusPlcHeartbeatStale;

  auto u32 = [&](int addr, std::uint32_t v) { EncodeUint32(v, o, {r + addr, 2}); };
  auto f32 = [&](int addr, double v) { EncodeFloat32(static_cast<float>(v), o, {r + addr, 2}); };
  r[hreg::kHeartbeat] = heartbeat_;
  r[hreg::kStatus] = status;
  r[hreg::kJobState] = static_cast<std::uint16_t>(job_.state);
  r[hreg::kAckSeq] = ack_seq_;
  r[hreg::kErrorCode] = static_cast<std::uint16_t>(error_);
  r[hreg::kProgress] = std::min<std::uint16_t>(job_.progress_permille, 1000);
  u32(hreg::kJobId, job_.job_id);
  f32(hreg::kMaxErrorMm, job_.max_abs_error_mm);
  f32(hreg::kRmsErrorMm, job_.rms_error_mm);
  f32(hreg::kRemovedVolumeMm3, job_.removed_volume_mm3);
  EncodeInt32(job_.max_undercut_um, o, {r + hreg::kMaxUndercutUm, 2});
  EncodeInt32(job_.max_gouge_um, o, {r + hreg::kMaxGougeUm, 2});
  r[hreg::kVerdict] = static_cast<std::uint16_t>(job_.verdict);
  r[hreg::kAckCommand] = static_cast<std::uint16_t>(ack_command_);
  const double pose[7] = {pose_.p_mm.x(), pose_.p_mm.y(), pose_.p_mm.z(), pose_.q.w(),
                          pose_.q.x(),    pose_.q.y(),    pose_.q.z()};
  for (int i = 0; i < 7; ++i) f32(hreg::kPose + 2 * i, pose[i]);
  u32(hreg::kPoseStampMs,
      static_cast<std::uint32_t>(
          std::chrono::duration_cast<milliseconds>(pose_.received.time_since_epoch()).count()));
  u32(hreg::kProgramId, job_.program_id);
  // Components the sensor does not give read 0, not NaN: many PLCs fault on a NaN.
  const Eigen::Vector3d f_n = force_.xyz_n.value_or(Eigen::Vector3d(0.0, 0.0, force_.normal_n));
  const double ft[6] = {f_n.x(), f_n.y(), f_n.z(), torque_nm_.x(), torque_nm_.y(), torque_nm_.z()};
  for (int i = 0; i < 6; ++i) f32(hreg::kForceTorque + 2 * i, ft[i]);
  u32(hreg::kForceCounter, force_counter_);
}

void HandshakeServer::Impl::ObservePlcRegisters(Clock::time_point now) {
  const std::uint16_t* t = mb_->tab_registers;
  const std::lock_guard lock(mu_);
  if (t[hreg::kPlcHeartbeat] != last_plc_heartbeat_) {
    last_plc_heartbeat_ = t[hreg::kPlcHeartbeat];
    plc_last_change_ = now;
  }
  // Act only on a change of req_seq, and one command at a time: a change seen while busy waits
  // for the running command's ack (the worker wakes this thread when it is done).
  if (t[hreg::kReqSeq] == last_dispatched_seq_ || busy_) return;
  const WordOrder o = config_.word_order;
  PendingCommand cmd;
  cmd.raw_command = t[hreg::kCommand];
  cmd.command = static_cast<Command>(cmd.raw_command);
  cmd.seq = t[hreg::kReqSeq];
  cmd.program_id = DecodeUint32({t + hreg::kCmdProgramId, 2}, o);
  cmd.job_id = DecodeUint32({t + hreg::kCmdJobId, 2}, o);
  last_dispatched_seq_ = cmd.seq;
  pending_ = cmd;
  busy_ = true;
  worker_cv_.notify_one();
}

void HandshakeServer::Impl::WorkerLoop() {
  while (true) {
    PendingCommand cmd;
    {
      std::unique_lock lock(mu_);
      worker_cv_.wait(lock, [&] { return stop_worker_ || pending_.has_value(); });
      if (!pending_) return;  // stopping, nothing left to run
      cmd = *pending_;
      pending_.reset();
    }
    const CommandResult result = Execute(cmd);
    if (result.error != CommandError::kNone) {
      spdlog::warn("modbus_server: command {} (req_seq {}) failed: {}: {}", cmd.raw_command,
                   cmd.seq, CommandErrorName(result.error), result.detail);
    }
    {
      // One critical section: the I/O thread copies the image between requests, so the results
      // and ack_seq become visible in the same request, and ack_seq never before the results.
      const std::lock_guard lock(mu_);
      if (result.error == CommandError::kNone && cmd.command != Command::kNone) job_ = result.job;
      error_ = result.error;
      ack_command_ = cmd.command;
      ack_seq_ = cmd.seq;  // last
      busy_ = false;
      ++counters_.commands;
    }
    Wake();  // a req_seq that changed meanwhile can be dispatched now
  }
}

CommandResult HandshakeServer::Impl::Execute(const PendingCommand& cmd) {
  try {
    switch (cmd.command) {
      case Command::kNone:
        return {};
      case Command::kValidate:
        return handler_.Validate(cmd.program_id);
      case Command::kRelease: {
        const auto now = Clock::now();
        bool stale = false;
        {
          const std::lock_guard lock(mu_);
          stale = PlcStaleLocked(now);
        }
        if (stale) {
          CommandResult refused{CommandError::kPlcHeartbeatStale,
                                "release of job " + std::to_string(cmd.job_id) +
                                    " refused: the PLC heartbeat (register 100) is stale",
                                {}};
          try {
            handler_.ReleaseRefused(cmd.job_id, refused.detail);
          } catch (...) {
            // The refusal stands whatever the handler's bookkeeping did.
          }
          return refused;
        }
        return handler_.Release(cmd.job_id);
      }
      case Command::kCancel:
        return handler_.Cancel(cmd.job_id);
      case Command::kResetFault:
        return handler_.ResetFault();
    }
    return {CommandError::kUnknownCommand,
            "command register 101 holds " + std::to_string(cmd.raw_command) +
                ", not 0..4 (none, validate, release, cancel, reset_fault)",
            {}};
  } catch (const std::exception& e) {
    return {CommandError::kInternal, std::string("the handler threw: ") + e.what(), {}};
  } catch (...) {
    return {CommandError::kInternal, "the handler threw a non-std exception", {}};
  }
}

HandshakeStatus HandshakeServer::Impl::status() const {
  const std::lock_guard lock(mu_);
  HandshakeStatus s = counters_;
  s.port = port_;
  s.clients = client_count_;
  const auto now = Clock::now();
  s.plc_heartbeat_stale = PlcStaleLocked(now);
  if (!started_) {
    s.state = LinkState::kUnconfigured;
    s.detail = "not started";
  } else if (flags_.fault) {
    s.state = LinkState::kFault;
    s.detail = "the daemon reports a fault";
  } else if (s.plc_heartbeat_stale) {
    s.state = LinkState::kMonitoring;
    s.detail =
        plc_last_change_
            ? "PLC heartbeat stale: unchanged for " +
                  std::to_string(
                      std::chrono::duration_cast<milliseconds>(now - *plc_last_change_).count()) +
                  " ms"
            : "PLC heartbeat stale: no change seen since start";
  } else {
    s.state = LinkState::kArmed;
  }
  return s;
}

HandshakeServer::HandshakeServer(HandshakeServerConfig config, HandshakeHandler& handler)
    : impl_(std::make_unique<Impl>(std::move(config), handler)) {}
HandshakeServer::~HandshakeServer() = default;
void HandshakeServer::Start() { impl_->Start(); }
void HandshakeServer::Stop() { impl_->Stop(); }
HandshakeStatus HandshakeServer::status() const { return impl_->status(); }
int HandshakeServer::port() const { return impl_->port(); }
void HandshakeServer::PublishJob(const JobSnapshot& job) { impl_->PublishJob(job); }
void HandshakeServer::PublishCellFlags(const CellFlags& flags) { impl_->PublishCellFlags(flags); }
void HandshakeServer::PublishPose(const PoseSample& pose) { impl_->PublishPose(pose); }
void HandshakeServer::PublishForce(const ForceSample& force, const Eigen::Vector3d& torque_nm,
                                   std::uint32_t sample_counter) {
  impl_->PublishForce(force, torque_nm, sample_counter);
}

}  // namespace surfgrind::drivers::modbus
