// The rig as a robot controller on Modbus TCP: a libmodbus server whose holding registers hold the
// latest sample, for surfgrindd's `modbus-tcp` cell link to poll. The map (docs/PROTOCOLS.md,
// "The rig's Modbus map"), every value float32 ABCD except the counter:
//   0..13   the tool pose X_BT: x, y, z mm; qw, qx, qy, qz
//   14..19  the wheel force: fx, fy, fz N (the rig measures the normal force only: fx = fy = 0)
//   20..21  uint32 sample counter, +1 per sample
// all in one block of 22 registers, so one poll reads a pose and its force together.
#pragma once

#include <Eigen/Geometry>
#include <atomic>
#include <cstdint>
#include <mutex>
#include <string>
#include <thread>
#include <vector>

namespace surfgrind::rig {

inline constexpr int kModbusMapRegisters = 22;

// The daemon's [cell_link] for this map, to paste into surfgrindd.toml.
std::string ModbusCellLinkToml(const std::string& host, int port, double rate_hz);

class ModbusRobotServer {
 public:
  // Listens on `address` (numeric IPv4) and `port` (0: any free one); throws surfgrind::Error
  // (kUnavailable naming --modbus-listen) when it cannot.
  ModbusRobotServer(const std::string& address, int port);
  ~ModbusRobotServer();
  ModbusRobotServer(const ModbusRobotServer&) = delete;
  ModbusRobotServer& operator=(const ModbusRobotServer&) = delete;

  int port() const { return port_; }
  // The next sample: written under the lock the reply is made under, so a poll never sees half.
  void Publish(const Eigen::Vector3d& p_mm, const Eigen::Quaterniond& q, double fz_n);
  // A silent controller: requests are read and not answered (a pulled cable, a hung PLC).
  void SetMute(bool mute) { mute_ = mute; }
  uint64_t requests() const { return requests_; }

 private:
  void Run();

  struct Impl;
  Impl* impl_ = nullptr;
  int port_ = 0;
  int listen_fd_ = -1;
  std::mutex mu_;  // guards the mapping
  std::atomic<bool> stop_{false}, mute_{false};
  std::atomic<uint64_t> requests_{0};
  uint32_t counter_ = 0;
  std::thread thread_;
};

}  // namespace surfgrind::rig
