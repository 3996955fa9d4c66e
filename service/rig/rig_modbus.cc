#include "rig/rig_modbus.h"

#include <errno.h>
#include <modbus/modbus.h>
#include <netinet/in.h>
#include <sys/select.h>
#include <sys/socket.h>
#include <unistd.h>

#include <algorithm>
#include <cstring>
#include <sstream>

#include "surfgrind/sim/error.h"

namespace surfgrind::rig {
namespace {

// float32 in ABCD: the high word first, as the Modbus convention has it.
void PutF32(uint16_t* regs, float v) {
  uint32_t bits;
  std::memcpy(&bits, &v, sizeof bits);
  regs[0] = static_cast<uint16_t>(bits >> 16);
  regs[1] = static_cast<uint16_t>(bits & 0xffff);
}

}  // namespace

std::string ModbusCellLinkToml(const std::string& host, int port, double rate_hz) {
  std::ostringstream t;
  t << "[cell_link]\nkind = \"modbus-tcp\"\nhost = \"" << host << "\"\nport = " << port
    << "\nrate_hz = " << rate_hz << "\npose_frame = \"tool\"\n\n[[cell_link.blocks]]\n"
    << "start_address = 0\ncount = " << kModbusMapRegisters << "\nfunction = \"holding\"\n";
  const char* names[] = {"x", "y", "z", "qw", "qx", "qy", "qz", "fx", "fy", "fz"};
  for (int i = 0; i < 10; ++i) {
    const bool length = i < 3, force = i >= 7;
    t << "\n[[cell_link.blocks.fields]]\nname = \"" << names[i] << "\"\noffset = " << 2 * i
      << "\ntype = \"float32\"\n";
    if (length) t << "unit = \"mm\"\n";
    if (force) t << "unit = \"N\"\n";
  }
  return t.str();
}

struct ModbusRobotServer::Impl {
  modbus_t* ctx = nullptr;
  modbus_mapping_t* map = nullptr;
  std::vector<int> clients;
};

ModbusRobotServer::ModbusRobotServer(const std::string& address, int port) : impl_(new Impl) {
  impl_->ctx = modbus_new_tcp(address.c_str(), port);
  if (!impl_->ctx) {
    delete impl_;
    throw Error(ErrorCode::kInvalidArgument, "--modbus-listen",
                "'" + address + "' is not a numeric IPv4 address");
  }
  listen_fd_ = modbus_tcp_listen(impl_->ctx, 4);
  if (listen_fd_ < 0) {
    const std::string why = modbus_strerror(errno);
    modbus_free(impl_->ctx);
    delete impl_;
    throw Error(ErrorCode::kUnavailable, "--modbus-listen",
                "cannot listen on " + address + ":" + std::to_string(port) + ": " + why);
  }
  sockaddr_in bound{};
  socklen_t len = sizeof bound;
  getsockname(listen_fd_, reinterpret_cast<sockaddr*>(&bound), &len);
  port_ = ntohs(bound.sin_port);
  impl_->map = modbus_mapping_new(0, 0, kModbusMapRegisters, 0);
  Publish(Eigen::Vector3d::Zero(), Eigen::Quaterniond::Identity(), 0);
  counter_ = 0;
  thread_ = std::thread([this] { Run(); });
}

ModbusRobotServer::~ModbusRobotServer() {
  stop_ = true;
  if (thread_.joinable()) thread_.join();
  for (int fd : impl_->clients) close(fd);
  close(listen_fd_);
  modbus_mapping_free(impl_->map);
  modbus_free(impl_->ctx);
  delete impl_;
}

void ModbusRobotServer::Publish(const Eigen::Vector3d& p_mm, const Eigen::Quaterniond& q,
                                double fz_n) {
  const double v[10] = {p_mm.x(), p_mm.y(), p_mm.z(), q.w(), q.x(), q.y(), q.z(), 0, 0, fz_n};
  std::lock_guard lock(mu_);
  uint16_t* regs = impl_->map->tab_registers;
  for (int i = 0; i < 10; ++i) PutF32(regs + 2 * i, static_cast<float>(v[i]));
  ++counter_;
  regs[20] = static_cast<uint16_t>(counter_ >> 16);
  regs[21] = static_cast<uint16_t>(counter_ & 0xffff);
}

// libmodbus's multi-client server pattern: one select loop; a client's request is read whole
// (the daemon's poller sends whole frames at once, so modbus_receive does not block on it).
void ModbusRobotServer::Run() {
  std::vector<uint8_t> query(MODBUS_TCP_MAX_ADU_LENGTH);
  while (!stop_) {
    fd_set set;
    FD_ZERO(&set);
    FD_SET(listen_fd_, &set);
    int max_fd = listen_fd_;
    for (int fd : impl_->clients) {
      FD_SET(fd, &set);
      max_fd = std::max(max_fd, fd);
    }
    timeval tv{0, 20000};
    if (select(max_fd + 1, &set, nullptr, nullptr, &tv) <= 0) continue;
    if (FD_ISSET(listen_fd_, &set)) {
      const int fd = accept(listen_fd_, nullptr, nullptr);
      if (fd >= 0) impl_->clients.push_back(fd);
    }
    for (size_t i = impl_->clients.size(); i-- > 0;) {
      const int fd = impl_->clients[i];
      if (!FD_ISSET(fd, &set)) continue;
      modbus_set_socket(impl_->ctx, fd);
      const int rc = modbus_receive(impl_->ctx, query.data());
      if (rc > 0) {
        ++requests_;
        if (mute_) continue;
        std::lock_guard lock(mu_);
        modbus_reply(impl_->ctx, query.data(), rc, impl_->map);
      } else if (rc == -1) {
        close(fd);
        impl_->clients.erase(impl_->clients.begin() + static_cast<std::ptrdiff_t>(i));
      }
    }
  }
}

}  // namespace surfgrind::rig
