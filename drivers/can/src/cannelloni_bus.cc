#include "surfgrind/drivers/can/cannelloni_bus.h"

#include <arpa/inet.h>
#include <fcntl.h>
#include <netinet/in.h>
#include <poll.h>
#include <sys/socket.h>
#include <sys/uio.h>
#include <unistd.h>

#include <spdlog/spdlog.h>

#include <algorithm>
#include <array>
#include <cerrno>
#include <cstring>
#include <ctime>
#include <string>
#include <utility>

namespace surfgrind::drivers::can {
namespace {

[[noreturn]] void Malformed(std::size_t offset, const std::string& why) {
  throw BusError(BusErrorCode::kMalformed,
                 "malformed cannelloni datagram at byte " + std::to_string(offset) + ": " + why);
}

std::string Errno(const std::string& call) { return call + ": " + std::strerror(errno); }

std::string Endpoint(const std::string& address, std::uint16_t port) {
  return address + ":" + std::to_string(port);
}

std::chrono::nanoseconds Now() {
  return std::chrono::duration_cast<std::chrono::nanoseconds>(
      std::chrono::system_clock::now().time_since_epoch());
}

}  // namespace

std::size_t CannelloniFrameSize(const CanFrame& frame) {
  return 4 + 1 + (frame.fd ? 1 : 0) + (frame.rtr ? 0 : frame.len);
}

std::vector<std::uint8_t> EncodeCannelloniPacket(std::uint8_t seq_no,
                                                 std::span<const CanFrame> frames) {
  if (frames.size() > 0xFFFF) {
    throw BusError(
        BusErrorCode::kInvalidFrame,
        "cannelloni packet: " + std::to_string(frames.size()) + " frames, at most 65535");
  }
  std::size_t size = kCannelloniHeaderSize;
  for (const CanFrame& frame : frames) {
    ValidateFrame(frame);
    size += CannelloniFrameSize(frame);
  }
  std::vector<std::uint8_t> out;
  out.reserve(size);
  out.push_back(kCannelloniVersion);
  out.push_back(kCannelloniOpData);
  out.push_back(seq_no);
  out.push_back(static_cast<std::uint8_t>(frames.size() >> 8));
  out.push_back(static_cast<std::uint8_t>(frames.size()));
  for (const CanFrame& frame : frames) {
    const std::uint32_t id = LinuxCanId(frame);
    for (int shift = 24; shift >= 0; shift -= 8)
      out.push_back(static_cast<std::uint8_t>(id >> shift));
    out.push_back(static_cast<std::uint8_t>(frame.len | (frame.fd ? kCannelloniFdFlag : 0)));
    if (frame.fd) {
      out.push_back(static_cast<std::uint8_t>((frame.brs ? kFdBrs : 0) | (frame.esi ? kFdEsi : 0)));
    }
    const auto payload = frame.payload();
    out.insert(out.end(), payload.begin(), payload.end());
  }
  return out;
}

CannelloniPacket DecodeCannelloniPacket(std::span<const std::uint8_t> d) {
  if (d.size() < kCannelloniHeaderSize) {
    Malformed(d.size(), "header cut short (" + std::to_string(d.size()) + " of 5 bytes)");
  }
  if (d[0] != kCannelloniVersion) {
    Malformed(0, "version " + std::to_string(d[0]) + ", expected 2");
  }
  if (d[1] != kCannelloniOpData) {
    Malformed(1, "op_code " + std::to_string(d[1]) + ", only 0 (DATA) is accepted");
  }
  CannelloniPacket packet;
  packet.seq_no = d[2];
  const std::size_t count = (std::size_t{d[3]} << 8) | d[4];
  std::size_t at = kCannelloniHeaderSize;
  packet.frames.reserve(count);
  for (std::size_t i = 0; i < count; ++i) {
    const std::string which = "frame " + std::to_string(i + 1) + " of " + std::to_string(count);
    if (d.size() - at < 5) Malformed(d.size(), which + " cut short in its id or length");
    const std::uint32_t id = (std::uint32_t{d[at]} << 24) | (std::uint32_t{d[at + 1]} << 16) |
                             (std::uint32_t{d[at + 2]} << 8) | d[at + 3];
    const std::uint8_t len_byte = d[at + 4];
    at += 5;
    CanFrame frame;
    frame.fd = (len_byte & kCannelloniFdFlag) != 0;
    frame.len = len_byte & 0x7F;
    frame.error = (id & kErrFlag) != 0;
    frame.extended = !frame.error && (id & kEffFlag) != 0;
    frame.rtr = !frame.error && (id & kRtrFlag) != 0;
    frame.id = id & kEffMask;  // kErrMask is the same 29 bits
    if (frame.fd) {
      if (at >= d.size()) Malformed(d.size(), which + " cut short before its FD flags");
      const std::uint8_t flags = d[at++];
      frame.brs = (flags & kFdBrs) != 0;
      frame.esi = (flags & kFdEsi) != 0;
      if (frame.rtr) Malformed(at - 6, which + ": RTR on a CAN FD frame");
      if (!IsFdLength(frame.len)) {
        Malformed(at - 2,
                  which + ": length " + std::to_string(frame.len) + " is not a CAN FD length");
      }
    } else if (frame.len > kClassicMaxLen) {
      Malformed(at - 1, which + ": length " + std::to_string(frame.len) + " over 8 (classic)");
    }
    if (!frame.rtr) {
      if (d.size() - at < frame.len) {
        Malformed(d.size(), which + " cut short: " + std::to_string(d.size() - at) + " of " +
                                std::to_string(frame.len) + " data bytes");
      }
      std::memcpy(frame.data.data(), d.data() + at, frame.len);
      at += frame.len;
    }
    try {
      ValidateFrame(frame);  // the rest: an id past 11 bits, an extended error frame, ...
    } catch (const BusError& e) {
      Malformed(at, which + ": " + e.what());
    }
    packet.frames.push_back(frame);
  }
  if (at != d.size()) {
    Malformed(at, std::to_string(d.size() - at) + " bytes left after " + std::to_string(count) +
                      " frame(s)");
  }
  return packet;
}

CannelloniBus::CannelloniBus(const CanBusConfig& config) : config_(config) {
  auto bad = [&](const std::string& why) {
    throw BusError(BusErrorCode::kInvalidConfig, "CAN bus (kind \"cannelloni\"): " + why);
  };
  in_addr local{}, remote{};
  if (inet_pton(AF_INET, config.local_address.c_str(), &local) != 1) {
    bad("local_address \"" + config.local_address + "\" is not a numeric IPv4 address");
  }
  if (config.remote_address.empty()) bad("field remote_address is missing");
  if (inet_pton(AF_INET, config.remote_address.c_str(), &remote) != 1) {
    bad("remote_address \"" + config.remote_address + "\" is not a numeric IPv4 address");
  }
  if (config.remote_port == 0) bad("field remote_port is missing (0)");
  if (config.flush_timeout.count() < 0) bad("flush_timeout is negative");
  remote_ip_ = remote.s_addr;
  remote_port_ = htons(config.remote_port);

  fd_ = socket(AF_INET, SOCK_DGRAM | SOCK_NONBLOCK | SOCK_CLOEXEC, 0);
  if (fd_ < 0) throw BusError(BusErrorCode::kIo, "cannelloni: " + Errno("socket(AF_INET, UDP)"));
  sockaddr_in addr{};
  addr.sin_family = AF_INET;
  addr.sin_addr = local;
  addr.sin_port = htons(config.local_port);
  if (bind(fd_, reinterpret_cast<const sockaddr*>(&addr), sizeof addr) != 0) {
    const std::string why =
        Errno("bind(" + Endpoint(config.local_address, config.local_port) + ")");
    ::close(fd_);
    throw BusError(BusErrorCode::kIo, "cannelloni: " + why);
  }
  socklen_t addr_len = sizeof addr;
  getsockname(fd_, reinterpret_cast<sockaddr*>(&addr), &addr_len);
  local_port_ = ntohs(addr.sin_port);
  // The kernel's receive time of each datagram (CLOCK_REALTIME, ns), as an SCM_TIMESTAMPNS cmsg:
  // a reader that wakes late must not make the frames look late. Without it every datagram is
  // stamped when read, and counted in no_kernel_timestamp.
  const int on = 1;
  if (setsockopt(fd_, SOL_SOCKET, SO_TIMESTAMPNS, &on, sizeof on) != 0) {
    spdlog::warn("cannelloni {}: {}; frames are stamped when read",
                 Endpoint(config.local_address, local_port_), Errno("setsockopt(SO_TIMESTAMPNS)"));
  }
  filters_ = config.filters;
  if (config.flush_timeout.count() > 0) {
    flusher_ = std::jthread([this](std::stop_token stop) { FlusherLoop(std::move(stop)); });
  }
}

CannelloniBus::~CannelloniBus() { Close(); }

std::string CannelloniBus::name() const {
  return "cannelloni " + Endpoint(config_.local_address, local_port_) + " <-> " +
         Endpoint(config_.remote_address, config_.remote_port);
}

void CannelloniBus::Send(const CanFrame& frame) {
  ValidateFrame(frame);
  {
    const std::lock_guard lock(mu_);
    if (closed_) throw BusError(BusErrorCode::kRefused, name() + ": closed");
    // A bus-off reported by the gateway's controller (an error frame it forwarded): the frame
    // would go nowhere.
    if (state_ == BusState::kBusOff) {
      throw BusError(BusErrorCode::kRefused,
                     name() + ": the remote bus is bus-off, cannot send " + FormatFrame(frame));
    }
  }
  const std::lock_guard lock(tx_mu_);
  const std::size_t size = CannelloniFrameSize(frame);
  if (batch_bytes_ + size > kCannelloniMaxDatagram) FlushLocked();
  if (batch_.empty()) batch_started_ = std::chrono::steady_clock::now();
  batch_.push_back(frame);
  batch_bytes_ += size;
  tx_frames_.fetch_add(1, std::memory_order_relaxed);
  if (config_.flush_timeout.count() == 0) {
    FlushLocked();
  } else if (batch_.size() == 1) {
    tx_cv_.notify_one();  // the flusher now has a deadline
  }
}

void CannelloniBus::Flush() {
  const std::lock_guard lock(tx_mu_);
  FlushLocked();
}

void CannelloniBus::FlushLocked() {
  if (batch_.empty()) return;
  const std::vector<std::uint8_t> bytes = EncodeCannelloniPacket(seq_no_++, batch_);
  const std::size_t frames = batch_.size();
  batch_.clear();
  batch_bytes_ = kCannelloniHeaderSize;
  sockaddr_in to{};
  to.sin_family = AF_INET;
  to.sin_addr.s_addr = remote_ip_;
  to.sin_port = remote_port_;
  const auto deadline = std::chrono::steady_clock::now() + config_.send_timeout;
  while (true) {
    const ssize_t n = sendto(fd_, bytes.data(), bytes.size(), MSG_NOSIGNAL,
                             reinterpret_cast<const sockaddr*>(&to), sizeof to);
    if (n == static_cast<ssize_t>(bytes.size())) return;
    if (n < 0 && errno == EINTR) continue;
    if (n < 0 && (errno == EAGAIN || errno == ENOBUFS) &&
        std::chrono::steady_clock::now() < deadline) {
      pollfd p{fd_, POLLOUT, 0};
      poll(&p, 1, 1);
      continue;
    }
    // UDP gives no delivery guarantee anyway, so a datagram the system will not take is counted
    // as lost frames (a real cannelloni peer would not see them either) and logged.
    const std::string why = n < 0 ? Errno("sendto") : "sendto: short write";
    tx_dropped_.fetch_add(frames, std::memory_order_relaxed);
    spdlog::warn("{}: {} frame(s) dropped: {}", name(), frames, why);
    return;
  }
}

void CannelloniBus::FlusherLoop(std::stop_token stop) {
  std::unique_lock lock(tx_mu_);
  while (!stop.stop_requested()) {
    if (batch_.empty()) {
      tx_cv_.wait(lock, stop, [this] { return !batch_.empty(); });
      continue;
    }
    const auto deadline = batch_started_ + config_.flush_timeout;
    if (std::chrono::steady_clock::now() >= deadline) {
      FlushLocked();
      continue;
    }
    // Wakes early only to stop; a batch that fills up is sent by Send itself and the deadline
    // of the new batch is re-read after the wait.
    tx_cv_.wait_until(lock, stop, deadline, [] { return false; });
  }
}

void CannelloniBus::TakeDatagram(std::span<const std::uint8_t> bytes,
                                 std::optional<std::chrono::nanoseconds> kernel_time) {
  CannelloniPacket packet;
  try {
    packet = DecodeCannelloniPacket(bytes);
  } catch (const BusError& e) {
    ++counters_.malformed;
    ++counters_.dropped;
    spdlog::warn("{}: {}", name(), e.what());
    return;
  }
  if (!kernel_time) ++counters_.no_kernel_timestamp;
  // All frames of a datagram arrived together, so they share its stamp.
  const std::chrono::nanoseconds stamp = kernel_time ? *kernel_time : Now();
  for (CanFrame& frame : packet.frames) {
    frame.timestamp = stamp;
    if (PassesFilters(frame, filters_)) rx_.push_back(frame);
  }
}

std::optional<CanFrame> CannelloniBus::Receive(std::chrono::milliseconds timeout) {
  const auto deadline = std::chrono::steady_clock::now() + timeout;
  std::array<std::uint8_t, 65536> buf;  // any UDP datagram, so an oversized one is seen whole
  // Room for the SCM_TIMESTAMPNS cmsg; aligned as cmsghdr needs.
  alignas(cmsghdr) std::array<std::uint8_t, CMSG_SPACE(sizeof(timespec))> control;
  while (true) {
    {
      const std::lock_guard lock(mu_);
      if (closed_) return std::nullopt;
      if (!rx_.empty()) {
        CanFrame frame = rx_.front();
        rx_.pop_front();
        ++counters_.rx_frames;
        TrackErrorFrame(frame, state_, counters_);
        return frame;
      }
    }
    sockaddr_in from{};
    iovec iov{buf.data(), buf.size()};
    msghdr msg{};
    msg.msg_name = &from;
    msg.msg_namelen = sizeof from;
    msg.msg_iov = &iov;
    msg.msg_iovlen = 1;
    msg.msg_control = control.data();
    msg.msg_controllen = control.size();
    const ssize_t n = recvmsg(fd_, &msg, 0);
    if (n >= 0) {
      std::optional<std::chrono::nanoseconds> kernel_time;
      for (cmsghdr* c = CMSG_FIRSTHDR(&msg); c != nullptr; c = CMSG_NXTHDR(&msg, c)) {
        if (c->cmsg_level == SOL_SOCKET && c->cmsg_type == SCM_TIMESTAMPNS &&
            c->cmsg_len >= CMSG_LEN(sizeof(timespec))) {
          timespec ts;
          std::memcpy(&ts, CMSG_DATA(c), sizeof ts);
          if (ts.tv_sec != 0 || ts.tv_nsec != 0) {
            kernel_time = std::chrono::seconds(ts.tv_sec) + std::chrono::nanoseconds(ts.tv_nsec);
          }
        }
      }
      const std::lock_guard lock(mu_);
      if (from.sin_addr.s_addr != remote_ip_ || from.sin_port != remote_port_) {
        ++counters_.wrong_peer;
        ++counters_.dropped;
        char ip[INET_ADDRSTRLEN] = "?";
        inet_ntop(AF_INET, &from.sin_addr, ip, sizeof ip);
        spdlog::warn("{}: datagram from {} dropped (not the configured remote)", name(),
                     Endpoint(ip, ntohs(from.sin_port)));
        continue;
      }
      TakeDatagram({buf.data(), static_cast<std::size_t>(n)}, kernel_time);
      continue;
    }
    if (errno == EINTR) continue;
    if (errno != EAGAIN && errno != EWOULDBLOCK) {
      // An ICMP port unreachable from an earlier send shows up here as ECONNREFUSED on some
      // stacks; nothing is lost on the receive side, so it is not an error of this call.
      if (errno != ECONNREFUSED) spdlog::warn("{}: {}", name(), Errno("recvmsg"));
    }
    const auto now = std::chrono::steady_clock::now();
    if (now >= deadline) return std::nullopt;
    const auto left = std::chrono::ceil<std::chrono::milliseconds>(deadline - now);
    pollfd p{fd_, POLLIN, 0};
    poll(&p, 1, static_cast<int>(std::min<std::int64_t>(left.count(), 60'000)));
  }
}

void CannelloniBus::SetFilters(std::vector<CanFilter> filters) {
  const std::lock_guard lock(mu_);
  filters_ = std::move(filters);
}

BusState CannelloniBus::state() const {
  const std::lock_guard lock(mu_);
  return state_;
}

CanBusCounters CannelloniBus::counters() const {
  const std::lock_guard lock(mu_);
  CanBusCounters c = counters_;
  c.tx_frames = tx_frames_.load(std::memory_order_relaxed);
  c.tx_dropped = tx_dropped_.load(std::memory_order_relaxed);
  c.dropped += c.tx_dropped;
  return c;
}

void CannelloniBus::Close() {
  if (flusher_.joinable()) {
    flusher_.request_stop();
    flusher_.join();
  }
  {
    const std::lock_guard lock(mu_);
    if (closed_) return;
  }
  Flush();
  const std::lock_guard lock(mu_);
  closed_ = true;
  state_ = BusState::kStopped;
  rx_.clear();
  if (fd_ >= 0) ::close(fd_);
  fd_ = -1;
}

}  // namespace surfgrind::drivers::can
