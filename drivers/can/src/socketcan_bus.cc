#include "surfgrind/drivers/can/socketcan_bus.h"

#include <fcntl.h>
#include <linux/can.h>
#include <linux/can/error.h>
#include <linux/can/raw.h>
#include <net/if.h>
#include <poll.h>
#include <sys/ioctl.h>
#include <sys/socket.h>
#include <sys/time.h>
#include <unistd.h>

#include <algorithm>
#include <cerrno>
#include <cstring>
#include <string>
#include <utility>

namespace surfgrind::drivers::can {
namespace {

std::string Errno(const std::string& call) { return call + ": " + std::strerror(errno); }

// SO_RXQ_OVFL is in <asm-generic/socket.h> on every architecture Debian ships; spelled out in
// case an old libc header lacks it.
#ifndef SO_RXQ_OVFL
#define SO_RXQ_OVFL 40
#endif

}  // namespace

bool SocketCanAvailable(std::string* why) {
  const int fd = socket(PF_CAN, SOCK_RAW | SOCK_CLOEXEC, CAN_RAW);
  if (fd < 0) {
    if (why) *why = Errno("socket(PF_CAN, SOCK_RAW, CAN_RAW)");
    return false;
  }
  ::close(fd);
  return true;
}

std::size_t ToKernelFrame(const CanFrame& frame, canfd_frame* out) {
  ValidateFrame(frame);
  std::memset(out, 0, sizeof *out);
  out->can_id = LinuxCanId(frame);
  out->len = frame.len;
  if (!frame.rtr) std::memcpy(out->data, frame.data.data(), frame.len);
  if (!frame.fd) return CAN_MTU;  // struct can_frame: len sits where can_dlc was
  out->flags = static_cast<__u8>((frame.brs ? CANFD_BRS : 0) | (frame.esi ? CANFD_ESI : 0));
  return CANFD_MTU;
}

CanFrame FromKernelFrame(const canfd_frame& in, std::size_t nbytes) {
  if (nbytes != CAN_MTU && nbytes != CANFD_MTU) {
    throw BusError(BusErrorCode::kMalformed,
                   "SocketCAN read " + std::to_string(nbytes) + " bytes, expected 16 or 72");
  }
  CanFrame frame;
  frame.fd = nbytes == CANFD_MTU;
  frame.error = (in.can_id & CAN_ERR_FLAG) != 0;
  frame.extended = !frame.error && (in.can_id & CAN_EFF_FLAG) != 0;
  frame.rtr = !frame.error && !frame.fd && (in.can_id & CAN_RTR_FLAG) != 0;
  frame.id = frame.error ? (in.can_id & CAN_ERR_MASK)
                         : (in.can_id & (frame.extended ? CAN_EFF_MASK : CAN_SFF_MASK));
  frame.len = std::min<std::uint8_t>(in.len, frame.fd ? CANFD_MAX_DLEN : CAN_MAX_DLEN);
  if (frame.fd) {
    frame.brs = (in.flags & CANFD_BRS) != 0;
    frame.esi = (in.flags & CANFD_ESI) != 0;
  }
  if (!frame.rtr) std::memcpy(frame.data.data(), in.data, frame.len);
  return frame;
}

SocketCanBus::SocketCanBus(const CanBusConfig& config)
    : interface_(config.channel), fd_frames_(config.fd), send_timeout_(config.send_timeout) {
  if (interface_.empty() || interface_.size() >= IFNAMSIZ) {
    throw BusError(BusErrorCode::kInvalidConfig, "CAN bus (kind \"socketcan\"): channel \"" +
                                                     interface_ +
                                                     "\" is not an interface name (1.." +
                                                     std::to_string(IFNAMSIZ - 1) + " characters)");
  }
  const std::string where = "socketcan " + interface_ + ": ";
  fd_ = socket(PF_CAN, SOCK_RAW | SOCK_NONBLOCK | SOCK_CLOEXEC, CAN_RAW);
  if (fd_ < 0)
    throw BusError(BusErrorCode::kIo, where + Errno("socket(PF_CAN, SOCK_RAW, CAN_RAW)"));
  auto fail = [&](BusErrorCode code, const std::string& why) {
    ::close(fd_);
    fd_ = -1;
    throw BusError(code, where + why);
  };
  ifreq ifr{};
  std::strncpy(ifr.ifr_name, interface_.c_str(), IFNAMSIZ - 1);
  if (ioctl(fd_, SIOCGIFINDEX, &ifr) != 0) fail(BusErrorCode::kIo, Errno("SIOCGIFINDEX"));
  const int ifindex = ifr.ifr_ifindex;
  if (fd_frames_) {
    if (ioctl(fd_, SIOCGIFMTU, &ifr) != 0) fail(BusErrorCode::kIo, Errno("SIOCGIFMTU"));
    if (ifr.ifr_mtu != CANFD_MTU) {
      fail(BusErrorCode::kInvalidConfig, "fd is set but the interface MTU is " +
                                             std::to_string(ifr.ifr_mtu) +
                                             ", not 72 (ip link set " + interface_ + " mtu 72)");
    }
    const int on = 1;
    if (setsockopt(fd_, SOL_CAN_RAW, CAN_RAW_FD_FRAMES, &on, sizeof on) != 0) {
      fail(BusErrorCode::kIo, Errno("setsockopt(CAN_RAW_FD_FRAMES)"));
    }
  }
  // Every error class: the state machine needs the controller reports and bus-off/restarted,
  // and the rest are counted.
  const can_err_mask_t err_mask = CAN_ERR_MASK;
  if (setsockopt(fd_, SOL_CAN_RAW, CAN_RAW_ERR_FILTER, &err_mask, sizeof err_mask) != 0) {
    fail(BusErrorCode::kIo, Errno("setsockopt(CAN_RAW_ERR_FILTER)"));
  }
  const int on = 1;
  if (setsockopt(fd_, SOL_SOCKET, SO_TIMESTAMP, &on, sizeof on) != 0) {
    fail(BusErrorCode::kIo, Errno("setsockopt(SO_TIMESTAMP)"));
  }
  // The kernel's count of frames dropped for a full receive buffer, as a cmsg: without it such
  // losses would only show as counter jumps in the decoder.
  setsockopt(fd_, SOL_SOCKET, SO_RXQ_OVFL, &on, sizeof on);
  try {
    ApplyFilters(config.filters);
  } catch (const BusError& e) {
    fail(BusErrorCode::kIo, e.what());
  }
  sockaddr_can addr{};
  addr.can_family = AF_CAN;
  addr.can_ifindex = ifindex;
  if (bind(fd_, reinterpret_cast<const sockaddr*>(&addr), sizeof addr) != 0) {
    fail(BusErrorCode::kIo, Errno("bind"));
  }
  if (ioctl(fd_, SIOCGIFFLAGS, &ifr) == 0 && !(ifr.ifr_flags & IFF_UP)) {
    state_ = BusState::kStopped;  // an interface that is down sends nothing until it is set up
  }
}

SocketCanBus::~SocketCanBus() { Close(); }

void SocketCanBus::ApplyFilters(const std::vector<CanFilter>& filters) {
  std::vector<can_filter> kernel;
  if (filters.empty()) {
    kernel.push_back({0, 0});  // the default after bind: everything
  }
  for (const CanFilter& f : filters) {
    kernel.push_back({f.id | (f.invert ? CAN_INV_FILTER : 0U), f.mask});
  }
  if (setsockopt(fd_, SOL_CAN_RAW, CAN_RAW_FILTER, kernel.data(),
                 static_cast<socklen_t>(kernel.size() * sizeof(can_filter))) != 0) {
    throw BusError(BusErrorCode::kIo, name() + ": " + Errno("setsockopt(CAN_RAW_FILTER)"));
  }
}

void SocketCanBus::SetFilters(std::vector<CanFilter> filters) {
  {
    const std::lock_guard lock(mu_);
    if (closed_) return;
  }
  ApplyFilters(filters);
}

void SocketCanBus::Send(const CanFrame& frame) {
  if (frame.fd && !fd_frames_) {
    throw BusError(BusErrorCode::kInvalidFrame,
                   name() + ": a CAN FD frame on a bus opened without fd: " + FormatFrame(frame));
  }
  canfd_frame kf;
  const std::size_t size = ToKernelFrame(frame, &kf);
  {
    const std::lock_guard lock(mu_);
    if (closed_) throw BusError(BusErrorCode::kRefused, name() + ": closed");
    if (state_ == BusState::kBusOff || state_ == BusState::kStopped) {
      throw BusError(BusErrorCode::kRefused,
                     name() + ": " + BusStateName(state_) + ", cannot send " + FormatFrame(frame));
    }
  }
  const auto deadline = std::chrono::steady_clock::now() + send_timeout_;
  while (true) {
    const ssize_t n = write(fd_, &kf, size);
    if (n == static_cast<ssize_t>(size)) break;
    if (n < 0 && errno == EINTR) continue;
    if (n < 0 && (errno == ENOBUFS || errno == EAGAIN)) {
      // The interface's transmit queue is full (txqueuelen); CAN raw sockets report ENOBUFS and
      // do not always wake POLLOUT, so poll in short steps until the send timeout.
      const auto now = std::chrono::steady_clock::now();
      if (now >= deadline) {
        throw BusError(BusErrorCode::kWouldBlock, name() + ": transmit queue full for " +
                                                      std::to_string(send_timeout_.count()) +
                                                      " ms, " + FormatFrame(frame) + " not sent");
      }
      pollfd p{fd_, POLLOUT, 0};
      poll(&p, 1, 1);
      continue;
    }
    if (n < 0 && errno == ENETDOWN) {
      const std::lock_guard lock(mu_);
      state_ = BusState::kStopped;
      throw BusError(BusErrorCode::kRefused, name() + ": interface is down");
    }
    throw BusError(BusErrorCode::kIo, name() + ": " + (n < 0 ? Errno("write") : "short write"));
  }
  const std::lock_guard lock(mu_);
  ++counters_.tx_frames;
}

std::optional<CanFrame> SocketCanBus::Receive(std::chrono::milliseconds timeout) {
  const auto deadline = std::chrono::steady_clock::now() + timeout;
  while (true) {
    {
      const std::lock_guard lock(mu_);
      if (closed_) return std::nullopt;
    }
    canfd_frame kf{};
    iovec iov{&kf, sizeof kf};
    alignas(cmsghdr) char control[CMSG_SPACE(sizeof(timeval)) + CMSG_SPACE(sizeof(std::uint32_t))];
    msghdr msg{};
    msg.msg_iov = &iov;
    msg.msg_iovlen = 1;
    msg.msg_control = control;
    msg.msg_controllen = sizeof control;
    const ssize_t n = recvmsg(fd_, &msg, 0);
    if (n < 0) {
      if (errno == EINTR) continue;
      if (errno != EAGAIN && errno != EWOULDBLOCK) {
        if (errno == ENETDOWN) {
          const std::lock_guard lock(mu_);
          state_ = BusState::kStopped;
          return std::nullopt;
        }
        throw BusError(BusErrorCode::kIo, name() + ": " + Errno("recvmsg"));
      }
      const auto now = std::chrono::steady_clock::now();
      if (now >= deadline) return std::nullopt;
      const auto left = std::chrono::ceil<std::chrono::milliseconds>(deadline - now);
      pollfd p{fd_, POLLIN, 0};
      poll(&p, 1, static_cast<int>(std::min<std::int64_t>(left.count(), 60'000)));
      continue;
    }
    const std::lock_guard lock(mu_);
    CanFrame frame;
    try {
      frame = FromKernelFrame(kf, static_cast<std::size_t>(n));
    } catch (const BusError&) {
      ++counters_.malformed;
      ++counters_.dropped;
      continue;
    }
    bool kernel_time = false;
    for (cmsghdr* c = CMSG_FIRSTHDR(&msg); c != nullptr; c = CMSG_NXTHDR(&msg, c)) {
      if (c->cmsg_level != SOL_SOCKET) continue;
      if (c->cmsg_type == SO_TIMESTAMP) {
        timeval tv;
        std::memcpy(&tv, CMSG_DATA(c), sizeof tv);
        frame.timestamp = std::chrono::seconds(tv.tv_sec) + std::chrono::microseconds(tv.tv_usec);
        kernel_time = true;
      } else if (c->cmsg_type == SO_RXQ_OVFL) {
        std::uint32_t drops;
        std::memcpy(&drops, CMSG_DATA(c), sizeof drops);
        // A running total since the socket opened (it wraps at 2^32).
        const std::uint32_t added = drops - kernel_drops_;
        kernel_drops_ = drops;
        counters_.overflow += added;
        counters_.dropped += added;
      }
    }
    // No stamp (SO_TIMESTAMP refused, or the control data cut): CanLink stamps it when read.
    if (!kernel_time) ++counters_.no_kernel_timestamp;
    ++counters_.rx_frames;
    if (frame.error) {
      TrackErrorFrame(frame, state_, counters_);
    } else if (state_ == BusState::kStopped) {
      state_ = BusState::kErrorActive;  // frames flow again: the interface was set up
    }
    return frame;
  }
}

BusState SocketCanBus::state() const {
  const std::lock_guard lock(mu_);
  return state_;
}

CanBusCounters SocketCanBus::counters() const {
  const std::lock_guard lock(mu_);
  return counters_;
}

void SocketCanBus::Close() {
  const std::lock_guard lock(mu_);
  if (closed_) return;
  closed_ = true;
  state_ = BusState::kStopped;
  if (fd_ >= 0) ::close(fd_);
  fd_ = -1;
}

}  // namespace surfgrind::drivers::can
