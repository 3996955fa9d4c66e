// The daemon's configuration: the shipped example is valid as written, every kind of mistake is
// named by file and key (or flag) with its reason, flags override the file, and the token, address
// and reload rules behave as deploy/surfgrindd.toml documents them.
#include <gtest/gtest.h>
#include <sys/stat.h>
#include <unistd.h>

#include <toml++/toml.h>
#include <CLI/CLI.hpp>
#include <algorithm>
#include <fstream>
#include <functional>
#include <set>
#include <thread>

#include "surfgrind/config/config.h"
#include "surfgrind/config/modbus.h"
#include "surfgrind/sim/error.h"

namespace surfgrind::config {
namespace {

namespace fs = std::filesystem;

const char* kCert = "-----BEGIN CERTIFICATE-----\nMIIBfake\n-----END CERTIFICATE-----\n";
const char* kKey = "-----BEGIN PRIVATE KEY-----\nMIIEfake\n-----END PRIVATE KEY-----\n";
const char* kSecretA = "0123456789abcdef0123456789abcdef";
const char* kSecretB = "fedcba9876543210fedcba9876543210";
const char* kSecretC = "ccccccccccccccccccccccccccccccc1";

// This process's scratch folder, removed when the process ends (ctest runs every case in a
// process of its own, and the test table writes its files while the cases are listed).
fs::path Dir() {
  struct TempDir {
    fs::path path =
        fs::temp_directory_path() / ("surfgrind_config_test_" + std::to_string(::getpid()));
    TempDir() { fs::create_directories(path); }
    ~TempDir() {
      std::error_code ec;
      fs::remove_all(path, ec);
    }
  };
  static const TempDir dir;
  return dir.path;
}

fs::path WriteFile(const std::string& name, const std::string& text) {
  const fs::path p = Dir() / name;
  fs::create_directories(p.parent_path());
  std::ofstream(p, std::ios::binary) << text;
  return p;
}

// The error `f` throws; a failure when it throws none.
Error ErrorOf(const std::function<void()>& f) {
  try {
    f();
  } catch (const Error& e) {
    return e;
  }
  ADD_FAILURE() << "expected an error";
  return Error(ErrorCode::kInternal, "", "");
}

// Parses and validates, as the daemon does at start.
DaemonConfig ParseAndValidate(const std::string& text) {
  DaemonConfig c = ParseConfig(text, "surfgrindd.toml", Dir());
  Validate(c);
  return c;
}

// The keys of a TOML document as "table.key" (arrays of tables count as one key).
std::set<std::string> KeysOf(const toml::table& root) {
  std::set<std::string> keys;
  for (auto&& [table, node] : root) {
    for (auto&& [key, value] : *node.as_table()) {
      keys.insert(std::string(table.str()) + "." + std::string(key.str()));
    }
  }
  return keys;
}

// Every key, as deploy/surfgrindd.toml documents them, with whether SIGHUP applies it live.
const std::vector<std::pair<std::string, bool>> kDocumentedKeys = {
    {"server.listen", false},
    {"server.allow_insecure_remote", false},
    {"server.max_message_mib", false},
    {"server.reflection", false},
    {"server.shutdown_grace_s", false},
    {"tls.cert_file", false},
    {"tls.key_file", false},
    {"tls.client_ca_file", false},
    {"auth.tokens", true},
    {"auth.tokens_file", true},
    {"workers.threads", false},
    {"workers.queue_capacity", true},
    {"workers.max_attempts", false},
    {"store.directory", false},
    {"store.max_finished_jobs", true},
    {"store.max_age_days", true},
    {"log.format", true},
    {"log.level", true},
    {"log.file", false},
    {"metrics.listen", false},
    {"release.link", false},
    {"release.directory", false},
    {"limits.max_program_points", false},
    {"limits.max_upload_mib", false},
    {"cell_link.kind", false},
    {"cell_link.local_address", false},
    {"cell_link.local_port", false},
    {"cell_link.remote_address", false},
    {"cell_link.remote_port", false},
    {"cell_link.channel", false},
    {"cell_link.base_id", false},
    {"cell_link.extended_ids", false},
    {"cell_link.max_counter_step", false},
    {"cell_link.file", false},
    {"cell_link.host", false},
    {"cell_link.port", false},
    {"cell_link.device", false},
    {"cell_link.baud", false},
    {"cell_link.parity", false},
    {"cell_link.data_bits", false},
    {"cell_link.stop_bits", false},
    {"cell_link.rs485", false},
    {"cell_link.unit_id", false},
    {"cell_link.rate_hz", false},
    {"cell_link.response_timeout_ms", false},
    {"cell_link.byte_timeout_ms", false},
    {"cell_link.reconnect_min_ms", false},
    {"cell_link.reconnect_max_ms", false},
    {"cell_link.stale_periods", false},
    {"cell_link.realtime_priority", false},
    {"cell_link.pose_frame", false},
    {"cell_link.blocks", false},
    {"modbus_server.enabled", false},
    {"modbus_server.bind_address", false},
    {"modbus_server.port", false},
    {"modbus_server.max_clients", false},
    {"modbus_server.word_order", false},
    {"modbus_server.heartbeat_period_ms", false},
    {"modbus_server.plc_heartbeat_period_ms", false},
    {"modbus_server.plc_stale_periods", false},
    {"modbus_server.frame_timeout_ms", false},
    {"modbus_server.idle_timeout_ms", false},
    {"calibration.mount", false},
    {"calibration.x_tw", false},
    {"calibration.x_bc", false},
    {"calibration.x_bw", false},
    {"calibration.x_tc", false},
};

std::set<std::string> DocumentedKeyNames() {
  std::set<std::string> keys;
  for (const auto& [key, live] : kDocumentedKeys) keys.insert(key);
  return keys;
}

// A config in which every key differs from its default (and a path that needs TOML escapes).
DaemonConfig EveryKeySet() {
  const fs::path tokens_file =
      WriteFile("every/tokens.toml",
                std::string("[[tokens]]\nname = \"plc\"\nrole = \"controller\"\ntoken = \"") +
                    kSecretC + "\"\n");
  fs::create_directories(Dir() / "every/release");
  DaemonConfig c;
  c.listen = "[::1]:6001";
  c.allow_insecure_remote = true;
  c.max_message_mib = 128;
  c.reflection = false;
  c.shutdown_grace_s = 30;
  c.tls_cert_file = WriteFile("every/server.crt", kCert);
  c.tls_key_file = WriteFile("every/server.key", kKey);
  c.tls_client_ca_file = WriteFile("every/ca.crt", kCert);
  c.tokens = {{"alice", kSecretA, Role::kOperator}, {"bob.viewer", kSecretB, Role::kViewer}};
  c.tokens_file = tokens_file;
  c.file_tokens = {{"plc", kSecretC, Role::kController}};
  c.workers = 3;
  c.queue_capacity = 5;
  c.max_attempts = 2;
  c.store_dir = Dir() / "every/we\"ird\\store dir";
  c.max_finished_jobs = 0;
  c.max_age_days = 0;
  c.log_format = "json";
  c.log_level = "debug";
  c.log_file = Dir() / "every/sg.log";
  c.metrics_listen = "";
  c.release_link = "directory";
  c.release_dir = Dir() / "every/release";
  c.max_program_points = 10;
  c.max_upload_mib = 1;
  // A cannelloni link with the robot holding the part (numbers that need all 17 digits).
  c.cell_link_kind = "cannelloni";
  c.cell_link_local_address = "127.0.0.1";
  c.cell_link_local_port = 20000;
  c.cell_link_remote_address = "127.0.0.2";
  c.cell_link_remote_port = 20001;
  c.cell_link_base_id = 0x1FFFFFF8;  // the last block of 29-bit ids
  c.cell_link_extended_ids = true;
  c.cell_link_max_counter_step = 40;
  c.calibration_x_tw = {0.1, -2.5, 300.25, 0.7071067811865476, 0.0, 0.7071067811865476, 0.0};
  c.calibration_x_bc = {1200, 0, 450, 0, 1, 0, 0};
  // The PLC's handshake server on every interface (allowed by allow_insecure_remote).
  c.modbus_server_enabled = true;
  c.modbus_server_bind_address = "0.0.0.0";
  c.modbus_server_port = 1502;
  c.modbus_server_max_clients = 3;
  c.modbus_server_word_order = "CDAB";
  c.modbus_server_heartbeat_period_ms = 50;
  c.modbus_server_plc_heartbeat_period_ms = 200;
  c.modbus_server_plc_stale_periods = 7;
  c.modbus_server_frame_timeout_ms = 250;
  c.modbus_server_idle_timeout_ms = 0;
  return c;
}

// EveryKeySet with its cannelloni keys back at their defaults, for another kind of link.
DaemonConfig WithoutCannelloni(DaemonConfig c) {
  const DaemonConfig d;
  c.cell_link_local_address = d.cell_link_local_address;
  c.cell_link_local_port = d.cell_link_local_port;
  c.cell_link_remote_address = d.cell_link_remote_address;
  c.cell_link_remote_port = d.cell_link_remote_port;
  c.cell_link_base_id = d.cell_link_base_id;
  c.cell_link_extended_ids = d.cell_link_extended_ids;
  c.cell_link_max_counter_step = d.cell_link_max_counter_step;
  return c;
}

// A register map with a pose (float32, the two word orders of x and qz differ from the rest) in
// holding registers and a force in input registers (int32 in hundredths of a N, word swapped),
// and a scale that needs all 17 digits.
std::vector<ModbusBlock> EveryBlockKeySet() {
  ModbusBlock pose{10, 16, "holding", {}};
  const char* names[] = {"x", "y", "z", "qw", "qx", "qy", "qz"};
  for (int i = 0; i < 7; ++i) {
    pose.fields.push_back({names[i], 2 * i, "float32", "ABCD", 1.0, i < 3 ? "mm" : ""});
  }
  pose.fields[0].word_order = "DCBA";
  pose.fields[6].word_order = "badc";  // the codec takes either case
  pose.fields.push_back({"tool_id", 14, "uint16", "BADC", 1.0, ""});
  pose.fields.push_back({"mode", 15, "int16", "ABCD", 1.0, ""});
  ModbusBlock force{200, 6, "input", {}};
  force.fields.push_back({"fz", 0, "int32", "CDAB", 0.01, "N"});
  force.fields.push_back({"fx", 2, "int16", "ABCD", 0.10000000000000001, "N"});
  force.fields.push_back({"fy", 3, "int16", "ABCD", -0.1, "N"});
  force.fields.push_back({"count", 4, "uint32", "ABCD", 3, ""});
  return {pose, force};
}

// A modbus-tcp link with every key of its own set.
DaemonConfig EveryModbusTcpKeySet() {
  DaemonConfig c = WithoutCannelloni(EveryKeySet());
  c.cell_link_kind = "modbus-tcp";
  c.cell_link_host = "10.1.2.3";
  c.cell_link_port = 1502;
  c.cell_link_unit_id = 0;
  c.cell_link_rate_hz = 250;
  c.cell_link_response_timeout_ms = 3;
  c.cell_link_byte_timeout_ms = 2;
  c.cell_link_reconnect_min_ms = 10;
  c.cell_link_reconnect_max_ms = 500;
  c.cell_link_stale_periods = 12;
  c.cell_link_realtime_priority = 5;
  c.cell_link_pose_frame = "flange";
  c.cell_link_blocks = EveryBlockKeySet();
  return c;
}

// A modbus-rtu link with the serial keys set (rate_hz needs all 17 digits).
DaemonConfig EveryModbusRtuKeySet() {
  DaemonConfig c = WithoutCannelloni(EveryKeySet());
  c.cell_link_kind = "modbus-rtu";
  c.cell_link_device = "/dev/ttyUSB1";
  c.cell_link_baud = 19200;
  c.cell_link_parity = "E";
  c.cell_link_data_bits = 7;
  c.cell_link_stop_bits = 2;
  c.cell_link_rs485 = true;
  c.cell_link_unit_id = 17;
  c.cell_link_rate_hz = 33.333333333333336;
  c.cell_link_blocks = EveryBlockKeySet();
  return c;
}

// A replay of a candump log.
DaemonConfig EveryReplayKeySet() {
  DaemonConfig c = WithoutCannelloni(EveryKeySet());
  c.cell_link_kind = "replay";
  c.cell_link_file = WriteFile("every/cell.log", "(1436509052.249713) vcan0 123#11223344\n");
  return c;
}

// The keys EveryKeySet cannot set together with its own (a socketcan channel, the other mount),
// with every other key as there.
DaemonConfig EveryOtherKeySet() {
  DaemonConfig c = EveryKeySet();
  const DaemonConfig d;
  c.cell_link_kind = "socketcan";
  c.cell_link_local_address = d.cell_link_local_address;
  c.cell_link_local_port = d.cell_link_local_port;
  c.cell_link_remote_address = d.cell_link_remote_address;
  c.cell_link_remote_port = d.cell_link_remote_port;
  c.cell_link_channel = "vcan0";
  c.calibration_mount = "wheel_on_robot";
  c.calibration_x_tw = c.calibration_x_bc = DaemonConfig::kIdentity;
  c.calibration_x_bw = {-1e-9, 1e6, 3, 0.5, 0.5, 0.5, 0.5};
  c.calibration_x_tc = {0, 0, 125, 1, 0, 0, 0};
  return c;
}

// ---- The example and the round trip ---------------------------------------------------------

TEST(DaemonConfig, ExampleFileParsesAndValidatesAsWritten) {
  const fs::path example = fs::path(SURFGRIND_SOURCE_DIR) / "deploy/surfgrindd.toml";
  const DaemonConfig c = LoadConfig(example);
  EXPECT_NO_THROW(Validate(c));
  // The example says its values are the defaults: loopback only, the store under /var/lib.
  EXPECT_EQ(c, DaemonConfig{});
  EXPECT_EQ(c.listen, "127.0.0.1:50051");
  EXPECT_EQ(c.metrics_listen, "127.0.0.1:9464");
  EXPECT_EQ(c.store_dir, fs::path("/var/lib/surfgrind"));
  EXPECT_FALSE(c.allow_insecure_remote);
  EXPECT_TRUE(IsLoopback(c.listen));
  EXPECT_TRUE(IsLoopback(c.metrics_listen));
}

TEST(DaemonConfig, ExampleFileWritesEveryKey) {
  // Read with toml++ directly, not through the code under test. auth.tokens is commented out
  // in the example (an empty [[auth.tokens]] cannot be written), so it is documented, not set.
  const toml::table example =
      toml::parse_file(std::string(SURFGRIND_SOURCE_DIR) + "/deploy/surfgrindd.toml");
  // So is the Modbus register map (no kind of the example's uses one).
  std::set<std::string> expected = DocumentedKeyNames();
  expected.erase("auth.tokens");
  expected.erase("cell_link.blocks");
  EXPECT_EQ(KeysOf(example), expected);
  std::ifstream in(std::string(SURFGRIND_SOURCE_DIR) + "/deploy/surfgrindd.toml");
  const std::string text((std::istreambuf_iterator<char>(in)), std::istreambuf_iterator<char>());
  EXPECT_NE(text.find("# [[auth.tokens]]"), std::string::npos);
  EXPECT_NE(text.find("# [[cell_link.blocks]]"), std::string::npos);
  EXPECT_NE(text.find("# [[cell_link.blocks.fields]]"), std::string::npos);
}

TEST(DaemonConfig, EveryKeyIsSetInTheRoundTripConfig) {
  // Guards the next test: a key left at its default would not be tested by the round trip.
  // (Several configs: some keys exclude each other, e.g. a socketcan channel and a cannelloni
  // peer, or a serial device and a TCP host.)
  std::set<std::string> changed;
  for (const DaemonConfig& c : {EveryKeySet(), EveryOtherKeySet(), EveryModbusTcpKeySet(),
                                EveryModbusRtuKeySet(), EveryReplayKeySet()}) {
    const ReloadPlan diff = ReloadableDiff(DaemonConfig{}, c);
    changed.insert(diff.applied.begin(), diff.applied.end());
    changed.insert(diff.need_restart.begin(), diff.need_restart.end());
  }
  EXPECT_EQ(changed, DocumentedKeyNames());
}

TEST(DaemonConfig, ToTomlParsesBackToAnEqualConfig) {
  for (const DaemonConfig& c : {EveryKeySet(), EveryOtherKeySet(), EveryModbusTcpKeySet(),
                                EveryModbusRtuKeySet(), EveryReplayKeySet()}) {
    EXPECT_NO_THROW(Validate(c)) << c.cell_link_kind;
    const std::string text = ToToml(c, /*redact_tokens=*/false);
    const DaemonConfig back = ParseConfig(text, "printed.toml");
    EXPECT_EQ(back, c) << text;
    // Printed as a complete TOML document with every key (the register map when there is one).
    std::set<std::string> printed = KeysOf(toml::parse(text));
    std::set<std::string> expected = DocumentedKeyNames();
    if (c.cell_link_blocks.empty()) expected.erase("cell_link.blocks");
    EXPECT_EQ(printed, expected) << c.cell_link_kind;
  }
  // The defaults too.
  EXPECT_EQ(ParseConfig(ToToml(DaemonConfig{}), "defaults.toml"), DaemonConfig{});
}

TEST(DaemonConfig, PrintConfigRedactsTokensAndTheRedactedFileIsRefused) {
  const DaemonConfig c = EveryKeySet();
  const std::string text = ToToml(c);
  EXPECT_EQ(text.find(kSecretA), std::string::npos);
  EXPECT_EQ(text.find(kSecretB), std::string::npos);
  EXPECT_EQ(text.find(kSecretC), std::string::npos);
  EXPECT_NE(text.find("name = \"alice\""), std::string::npos);
  const Error e = ErrorOf([&] { ParseConfig(text, "printed.toml"); });
  EXPECT_EQ(e.code(), ErrorCode::kInvalidArgument);
  EXPECT_EQ(e.where(), "printed.toml: auth.tokens[0].token");
  EXPECT_EQ(e.reason(),
            "is the \"<redacted>\" placeholder that --print-config writes; put the real token "
            "here");
}

TEST(DaemonConfig, RelativePathsResolveAgainstTheConfigFilesFolder) {
  const fs::path file = WriteFile("rel/conf/surfgrindd.toml",
                                  "[store]\ndirectory = \"../state\"\n[log]\nfile = \"sg.log\"\n");
  const DaemonConfig c = LoadConfig(file);
  EXPECT_EQ(c.store_dir, Dir() / "rel/state");
  EXPECT_EQ(c.log_file, Dir() / "rel/conf/sg.log");
}

// ---- Bad configs ------------------------------------------------------------------------------

struct BadCase {
  const char* name;
  std::string toml;
  std::string where;
  std::string reason;
};

void PrintTo(const BadCase& c, std::ostream* os) { *os << c.name; }

class BadConfig : public testing::TestWithParam<BadCase> {};

TEST_P(BadConfig, NamesTheKeyAndTheReason) {
  const BadCase& c = GetParam();
  const Error e = ErrorOf([&] { ParseAndValidate(c.toml); });
  EXPECT_EQ(e.code(), ErrorCode::kInvalidArgument);
  EXPECT_EQ(e.where(), c.where);
  EXPECT_EQ(e.reason(), c.reason);
  // No secret ever reaches a message.
  for (const char* secret : {kSecretA, kSecretB, "short-secret"}) {
    EXPECT_EQ(std::string(e.what()).find(secret), std::string::npos);
  }
}

std::string Tls() {
  return "[tls]\ncert_file = \"" + WriteFile("tls/server.crt", kCert).string() +
         "\"\nkey_file = \"" + WriteFile("tls/server.key", kKey).string() + "\"\n";
}
std::string Token(const char* name, const char* role, const char* secret) {
  return std::string("[[auth.tokens]]\nname = \"") + name + "\"\nrole = \"" + role +
         "\"\ntoken = \"" + secret + "\"\n";
}
const std::string kOpen =
    "To listen anyway, insecurely (anyone who reaches the port can submit "
    "and release programs), set server.allow_insecure_remote = true or "
    "pass --allow-insecure-remote";
const std::string kNeeds =
    "is beyond loopback, which needs TLS (tls.cert_file and tls.key_file) "
    "and tokens (auth.tokens or auth.tokens_file); missing: ";

INSTANTIATE_TEST_SUITE_P(
    Table, BadConfig,
    testing::Values(
        // Wrong types name the expected type.
        BadCase{"IntAsString", "[workers]\nqueue_capacity = \"64\"\n",
                "surfgrindd.toml: workers.queue_capacity", "must be an integer, got a string"},
        BadCase{"IntAsFloat", "[server]\nmax_message_mib = 64.0\n",
                "surfgrindd.toml: server.max_message_mib",
                "must be an integer, got a floating-point number"},
        BadCase{"BoolAsInt", "[server]\nreflection = 1\n", "surfgrindd.toml: server.reflection",
                "must be a boolean (true or false), got an integer"},
        BadCase{"PathAsArray", "[store]\ndirectory = [\"/a\"]\n",
                "surfgrindd.toml: store.directory", "must be a string (a path), got an array"},
        BadCase{"TableAsValue", "server = 1\n", "surfgrindd.toml: server",
                "must be a table, got an integer"},
        BadCase{"TokensAsOneTable", "[auth.tokens]\nname = \"a\"\n", "surfgrindd.toml: auth.tokens",
                "must be an array of tables ([[auth.tokens]] name, role, token), got a table"},
        // Unknown keys, with near misses suggested.
        BadCase{"MisspeltKey", "[workers]\nqueue_capcity = 3\n",
                "surfgrindd.toml: workers.queue_capcity",
                "unknown key; did you mean queue_capacity?"},
        BadCase{"UnknownKey", "[workers]\ncolour = 3\n", "surfgrindd.toml: workers.colour",
                "unknown key"},
        BadCase{"MisspeltTable", "[sever]\nlisten = \"127.0.0.1:1\"\n", "surfgrindd.toml: sever",
                "unknown table; did you mean [server]?"},
        BadCase{"KeyOutsideItsTable", "listen = \"127.0.0.1:1\"\n", "surfgrindd.toml: listen",
                "unknown key; did you mean server.listen or metrics.listen?"},
        BadCase{"FirstUnknownInFileOrder", "[log]\nlevle = \"info\"\n[auth]\ntoken_file = \"x\"\n",
                "surfgrindd.toml: log.levle", "unknown key; did you mean level?"},
        BadCase{"UnknownTokenKey", Token("a", "viewer", kSecretA) + "roles = \"x\"\n",
                "surfgrindd.toml: auth.tokens[0].roles", "unknown key; did you mean role?"},
        // Out of range and enumerations.
        BadCase{"QueueCapacityZero", "[workers]\nqueue_capacity = 0\n",
                "surfgrindd.toml: workers.queue_capacity", "must be >= 1, got 0"},
        BadCase{"MaxAttemptsZero", "[workers]\nmax_attempts = 0\n",
                "surfgrindd.toml: workers.max_attempts", "must be >= 1, got 0"},
        BadCase{"TooManyWorkers", "[workers]\nthreads = 5000\n", "surfgrindd.toml: workers.threads",
                "must be <= 1024, got 5000"},
        BadCase{"NoGrace", "[server]\nshutdown_grace_s = 0\n",
                "surfgrindd.toml: server.shutdown_grace_s", "must be >= 1, got 0"},
        BadCase{"HugeInteger", "[store]\nmax_finished_jobs = 9999999999999\n",
                "surfgrindd.toml: store.max_finished_jobs",
                "must be <= 1000000000, got 9999999999999"},
        BadCase{"MessageOverGrpcLimit", "[server]\nmax_message_mib = 4096\n",
                "surfgrindd.toml: server.max_message_mib", "must be <= 2047, got 4096"},
        BadCase{"LogFormat", "[log]\nformat = \"jsn\"\n", "surfgrindd.toml: log.format",
                "must be \"text\" or \"json\", got \"jsn\""},
        BadCase{"LogLevel", "[log]\nlevel = \"verbose\"\n", "surfgrindd.toml: log.level",
                "must be \"trace\", \"debug\", \"info\", \"warn\", \"error\", \"critical\" or "
                "\"off\", got \"verbose\""},
        BadCase{"ReleaseLink", "[release]\nlink = \"modbus\"\n", "surfgrindd.toml: release.link",
                "must be \"loopback\" or \"directory\", got \"modbus\""},
        BadCase{"EmptyStore", "[store]\ndirectory = \"\"\n", "surfgrindd.toml: store.directory",
                "must not be empty (the job store's folder)"},
        // Listen addresses.
        BadCase{"ListenWithoutPort", "[server]\nlisten = \"localhost\"\n",
                "surfgrindd.toml: server.listen",
                "\"localhost\" has no port; write host:port, [v6]:port or unix:/path"},
        BadCase{"ListenPortTooBig", "[server]\nlisten = \"127.0.0.1:70000\"\n",
                "surfgrindd.toml: server.listen",
                "\"127.0.0.1:70000\" has the port 70000; ports are 0 to 65535"},
        BadCase{"ListenPortNotANumber", "[server]\nlisten = \"127.0.0.1:http\"\n",
                "surfgrindd.toml: server.listen",
                "\"127.0.0.1:http\" has the port \"http\"; write host:port, [v6]:port or "
                "unix:/path (port 0 picks a free one)"},
        BadCase{"ListenBadIpv4", "[server]\nlisten = \"300.1.2.3:50051\"\n",
                "surfgrindd.toml: server.listen",
                "\"300.1.2.3:50051\": \"300.1.2.3\" is not an IPv4 address"},
        BadCase{"ListenIpv6WithoutBrackets", "[server]\nlisten = \"::1:50051\"\n",
                "surfgrindd.toml: server.listen",
                "\"::1:50051\": an IPv6 address needs brackets, e.g. [::1]:50051"},
        BadCase{"ListenBadIpv6", "[server]\nlisten = \"[::g]:50051\"\n",
                "surfgrindd.toml: server.listen",
                "\"[::g]:50051\": \"::g\" is not an IPv6 address"},
        BadCase{"ListenNoHost", "[server]\nlisten = \":50051\"\n", "surfgrindd.toml: server.listen",
                "\":50051\" has no host; write 127.0.0.1:PORT (this machine) or 0.0.0.0:PORT "
                "(every interface)"},
        BadCase{"ListenEmptyUnixPath", "[server]\nlisten = \"unix:\"\n",
                "surfgrindd.toml: server.listen",
                "\"unix:\" has no socket path; write unix:/path/to/socket"},
        BadCase{"MetricsOnUnixSocket", "[metrics]\nlisten = \"unix:/run/m.sock\"\n",
                "surfgrindd.toml: metrics.listen",
                "must be host:port (Prometheus scrapes over TCP), or \"\" for no metrics"},
        BadCase{"MetricsOnTheApiPort",
                "[server]\nlisten = \"127.0.0.1:9000\"\n[metrics]\nlisten = \"127.0.0.1:9000\"\n",
                "surfgrindd.toml: metrics.listen",
                "\"127.0.0.1:9000\" takes the port 9000 that server.listen (\"127.0.0.1:9000\") "
                "uses; the metrics need a port of their own"},
        // TLS.
        BadCase{"TlsCertWithoutKey",
                "[tls]\ncert_file = \"" + WriteFile("half/server.crt", kCert).string() + "\"\n",
                "surfgrindd.toml: tls.key_file",
                "is empty but tls.cert_file is set; TLS needs both (or neither)"},
        BadCase{"TlsKeyWithoutCert",
                "[tls]\nkey_file = \"" + WriteFile("half/server.key", kKey).string() + "\"\n",
                "surfgrindd.toml: tls.cert_file",
                "is empty but tls.key_file is set; TLS needs both (or neither)"},
        BadCase{"ClientCaWithoutServerCert",
                "[tls]\nclient_ca_file = \"" + WriteFile("half/ca.crt", kCert).string() + "\"\n",
                "surfgrindd.toml: tls.client_ca_file",
                "is set but tls.cert_file and tls.key_file are not; mTLS needs the server's "
                "certificate and key too"},
        BadCase{"TlsCertMissing",
                "[tls]\ncert_file = \"missing/server.crt\"\nkey_file = \"" +
                    WriteFile("half/server.key", kKey).string() + "\"\n",
                "surfgrindd.toml: tls.cert_file",
                "names " + (Dir() / "missing/server.crt").string() + ", which does not exist"},
        BadCase{
            "TlsKeyIsACertificate",
            "[tls]\ncert_file = \"" + WriteFile("swap/server.crt", kCert).string() +
                "\"\nkey_file = \"" + WriteFile("swap/server.key", kCert).string() + "\"\n",
            "surfgrindd.toml: tls.key_file",
            "names " + (Dir() / "swap/server.key").string() + ", which holds no PEM private key"},
        BadCase{"TlsKeyEncrypted",
                "[tls]\ncert_file = \"" + WriteFile("enc/server.crt", kCert).string() +
                    "\"\nkey_file = \"" +
                    WriteFile("enc/server.key",
                              "-----BEGIN ENCRYPTED PRIVATE KEY-----\nMII\n-----END ENCRYPTED "
                              "PRIVATE KEY-----\n")
                        .string() +
                    "\"\n",
                "surfgrindd.toml: tls.key_file",
                "names " + (Dir() / "enc/server.key").string() +
                    ", an encrypted private key; gRPC needs it unencrypted (openssl pkey -in "
                    "encrypted.key -out server.key)"},
        BadCase{"TlsCertIsDirectory",
                "[tls]\ncert_file = \"" + Dir().string() + "\"\nkey_file = \"" +
                    WriteFile("dir/server.key", kKey).string() + "\"\n",
                "surfgrindd.toml: tls.cert_file",
                "names " + Dir().string() + ", which is a directory"},
        // Beyond loopback.
        BadCase{"RemoteWithoutTlsAndTokens", "[server]\nlisten = \"0.0.0.0:50051\"\n",
                "surfgrindd.toml: server.listen",
                "\"0.0.0.0:50051\" " + kNeeds + "TLS and tokens. " + kOpen},
        BadCase{"RemoteWithTlsWithoutTokens", "[server]\nlisten = \"[::]:50051\"\n" + Tls(),
                "surfgrindd.toml: server.listen", "\"[::]:50051\" " + kNeeds + "tokens. " + kOpen},
        BadCase{"RemoteWithTokensWithoutTls",
                "[server]\nlisten = \"10.0.0.5:50051\"\n" + Token("a", "viewer", kSecretA),
                "surfgrindd.toml: server.listen", "\"10.0.0.5:50051\" " + kNeeds + "TLS. " + kOpen},
        BadCase{"HostNameIsNotAssumedLoopback", "[server]\nlisten = \"cell3-ipc:50051\"\n",
                "surfgrindd.toml: server.listen",
                "\"cell3-ipc:50051\" " + kNeeds + "TLS and tokens. " + kOpen},
        // Tokens.
        BadCase{"TokenTooShort", Token("a", "viewer", "short-secret"),
                "surfgrindd.toml: auth.tokens[0].token",
                "has 12 characters, expected 16 to 512 (e.g. openssl rand -hex 32)"},
        BadCase{"TokenWithSpace", Token("a", "viewer", "0123456789 abcdef"),
                "surfgrindd.toml: auth.tokens[0].token",
                "has a space, a control or a non-ASCII character; it travels in an HTTP header "
                "(printable ASCII only)"},
        BadCase{"TokenRoleUnknown", Token("a", "admin", kSecretA),
                "surfgrindd.toml: auth.tokens[0].role",
                "must be \"viewer\", \"operator\" or \"controller\", got \"admin\""},
        BadCase{"TokenWithoutRole", "[[auth.tokens]]\nname = \"a\"\ntoken = \"x\"\n",
                "surfgrindd.toml: auth.tokens[0].role", "is missing"},
        BadCase{"TokenNameEmpty", Token("", "viewer", kSecretA),
                "surfgrindd.toml: auth.tokens[0].name", "must not be empty"},
        BadCase{"TokenNameWithSpace", Token("cell 3", "viewer", kSecretA),
                "surfgrindd.toml: auth.tokens[0].name",
                "\"cell 3\" has a character other than letters, digits and . _ @ -"},
        BadCase{"TokenSecretTwice",
                Token("a", "viewer", kSecretA) + Token("b", "controller", kSecretB) +
                    Token("c", "operator", kSecretA),
                "surfgrindd.toml: auth.tokens[2].token",
                "is the same secret as surfgrindd.toml: auth.tokens[0] (\"a\"); each secret maps "
                "to one role"},
        BadCase{"TokensFileMissing", "[auth]\ntokens_file = \"nope/tokens.toml\"\n",
                "surfgrindd.toml: auth.tokens_file",
                "names " + (Dir() / "nope/tokens.toml").string() + ", which does not exist"},
        BadCase{"TokensFileEmpty",
                "[auth]\ntokens_file = \"" + WriteFile("empty/tokens.toml", "# none\n").string() +
                    "\"\n",
                "surfgrindd.toml: auth.tokens_file",
                "names " + (Dir() / "empty/tokens.toml").string() +
                    ", which holds no [[tokens]]; an empty list would turn authentication off "
                    "(remove auth.tokens_file for the loopback development mode)"},
        BadCase{"TokensFileUnknownKey",
                "[auth]\ntokens_file = \"" +
                    WriteFile("bad/tokens.toml", "[[token]]\nname = \"a\"\n").string() + "\"\n",
                (Dir() / "bad/tokens.toml").string() + ": token",
                "unknown key; a tokens file holds [[tokens]] entries (name, role, token) only; "
                "did you mean tokens?"},
        BadCase{"TokensFileEntry",
                "[auth]\ntokens_file = \"" +
                    WriteFile("bad2/tokens.toml",
                              std::string("[[tokens]]\nname = \"a\"\nrole = \"viewer\"\ntoken = "
                                          "\"") +
                                  kSecretA +
                                  "\"\n[[tokens]]\nname = \"b\"\nrole = \"root\"\n"
                                  "token = \"" +
                                  kSecretB + "\"\n")
                        .string() +
                    "\"\n",
                (Dir() / "bad2/tokens.toml").string() + ": tokens[1].role",
                "must be \"viewer\", \"operator\" or \"controller\", got \"root\""},
        BadCase{"TokensFileRepeatsAnInlineSecret",
                "[auth]\ntokens_file = \"" +
                    WriteFile("dup/tokens.toml",
                              std::string("[[tokens]]\nname = \"b\"\nrole = \"controller\"\n"
                                          "token = \"") +
                                  kSecretA + "\"\n")
                        .string() +
                    "\"\n" + Token("a", "viewer", kSecretA),
                (Dir() / "dup/tokens.toml").string() + ": tokens[0].token",
                "is the same secret as surfgrindd.toml: auth.tokens[0] (\"a\"); each secret maps "
                "to one role"},
        // Store, log and release.
        BadCase{"StoreIsAFile",
                "[store]\ndirectory = \"" + WriteFile("store-file", "x").string() + "\"\n",
                "surfgrindd.toml: store.directory",
                "names " + (Dir() / "store-file").string() + ", which is not a directory"},
        BadCase{"LogFileFolderMissing", "[log]\nfile = \"no/such/dir/sg.log\"\n",
                "surfgrindd.toml: log.file",
                "names " + (Dir() / "no/such/dir/sg.log").string() + ", but its folder " +
                    (Dir() / "no/such/dir").string() + " does not exist"},
        BadCase{"DirectoryLinkWithoutDirectory", "[release]\nlink = \"directory\"\n",
                "surfgrindd.toml: release.directory",
                "is empty but release.link is \"directory\"; name the folder the robot controller "
                "reads released programs from"},
        BadCase{"DirectoryLinkToMissingFolder",
                "[release]\nlink = \"directory\"\ndirectory = \"robot/out\"\n",
                "surfgrindd.toml: release.directory",
                "names " + (Dir() / "robot/out").string() + ", which is not an existing directory"},
        BadCase{"DirectoryWithLoopbackLink", "[release]\ndirectory = \"/srv/robot\"\n",
                "surfgrindd.toml: release.directory",
                "is set but release.link is \"loopback\", which does not use it; set release.link "
                "= \"directory\" or clear the directory"},
        // The cell link and the calibration.
        BadCase{"CellLinkKind", "[cell_link]\nkind = \"modbus\"\n",
                "surfgrindd.toml: cell_link.kind",
                "must be \"\", \"cannelloni\", \"socketcan\", \"loopback\", \"replay\", "
                "\"modbus-tcp\" or \"modbus-rtu\", got \"modbus\""},
        BadCase{"CellLinkUnknownKey", "[cell_link]\nremote_host = \"1.2.3.4\"\n",
                "surfgrindd.toml: cell_link.remote_host", "unknown key; did you mean remote_port?"},
        BadCase{"CellLinkPortTooLarge", "[cell_link]\nlocal_port = 70000\n",
                "surfgrindd.toml: cell_link.local_port", "must be <= 65535, got 70000"},
        BadCase{"CellLinkBaseIdNotAMultipleOf8",
                "[cell_link]\nkind = \"loopback\"\nbase_id = 0x121\n",
                "surfgrindd.toml: cell_link.base_id",
                "must be a multiple of 8 (the block of 8 ids shares one filter), got 289"},
        BadCase{"CellLinkBaseIdBeyond11Bits", "[cell_link]\nbase_id = 0x800\n",
                "surfgrindd.toml: cell_link.base_id", "must be <= 2040, got 2048"},
        BadCase{"CellLinkBaseIdBeyond29Bits",
                "[cell_link]\nkind = \"loopback\"\nchannel = \"c\"\nextended_ids = true\n"
                "base_id = 0x20000000\n",
                "surfgrindd.toml: cell_link.base_id", "must be <= 536870904, got 536870912"},
        BadCase{"CellLinkCounterStepZero",
                "[cell_link]\nkind = \"loopback\"\nchannel = \"c\"\nmax_counter_step = 0\n",
                "surfgrindd.toml: cell_link.max_counter_step", "must be >= 1, got 0"},
        BadCase{"CellLinkCounterStepPastHalfTheCounter",
                "[cell_link]\nkind = \"loopback\"\nchannel = \"c\"\nmax_counter_step = 128\n",
                "surfgrindd.toml: cell_link.max_counter_step", "must be <= 127, got 128"},
        BadCase{"CannelloniWithoutPeer", "[cell_link]\nkind = \"cannelloni\"\nremote_port = 9\n",
                "surfgrindd.toml: cell_link.remote_address",
                "is empty but cell_link.kind is \"cannelloni\"; name the peer's IPv4 address"},
        BadCase{"CannelloniWithoutPeerPort",
                "[cell_link]\nkind = \"cannelloni\"\nremote_address = \"127.0.0.1\"\n",
                "surfgrindd.toml: cell_link.remote_port",
                "is 0 but cell_link.kind is \"cannelloni\"; name the port the peer listens on"},
        BadCase{"CannelloniWithChannel",
                "[cell_link]\nkind = \"cannelloni\"\nremote_address = \"127.0.0.1\"\n"
                "remote_port = 9\nchannel = \"can0\"\n",
                "surfgrindd.toml: cell_link.channel",
                "is set but cell_link.kind = \"cannelloni\" does not use it"},
        BadCase{"SocketcanWithoutChannel", "[cell_link]\nkind = \"socketcan\"\n",
                "surfgrindd.toml: cell_link.channel",
                "is empty but cell_link.kind is \"socketcan\"; name the interface (\"can0\")"},
        BadCase{"SocketcanWithPeer",
                "[cell_link]\nkind = \"socketcan\"\nchannel = \"can0\"\nremote_port = 9\n",
                "surfgrindd.toml: cell_link.remote_port",
                "is set but cell_link.kind = \"socketcan\" does not use it"},
        BadCase{"NoCellLinkButAPeer", "[cell_link]\nremote_address = \"127.0.0.1\"\n",
                "surfgrindd.toml: cell_link.remote_address",
                "is set but no cell link (cell_link.kind = \"\") does not use it"},
        BadCase{"Mount", "[calibration]\nmount = \"robot\"\n", "surfgrindd.toml: calibration.mount",
                "must be \"part_on_robot\" or \"wheel_on_robot\", got \"robot\""},
        BadCase{"TransformNotAnArray", "[calibration]\nx_tw = 1.0\n",
                "surfgrindd.toml: calibration.x_tw",
                "must be an array [x, y, z, qw, qx, qy, qz] (mm, unit quaternion), got a "
                "floating-point number"},
        BadCase{"TransformTooShort", "[calibration]\nx_bc = [0, 0, 0, 1]\n",
                "surfgrindd.toml: calibration.x_bc",
                "must have 7 numbers [x, y, z, qw, qx, qy, qz], got 4"},
        BadCase{"TransformElementNotANumber", "[calibration]\nx_bc = [0, 0, \"z\", 1, 0, 0, 0]\n",
                "surfgrindd.toml: calibration.x_bc[2]", "must be a number, got a string"},
        BadCase{"TransformNotFinite", "[calibration]\nx_tw = [nan, 0, 0, 1, 0, 0, 0]\n",
                "surfgrindd.toml: calibration.x_tw", "element 0 is not a finite number"},
        BadCase{"QuaternionNotUnit", "[calibration]\nx_tw = [0, 0, 0, 1, 0.1, 0, 0]\n",
                "surfgrindd.toml: calibration.x_tw",
                "has a quaternion [qw, qx, qy, qz] of norm 1.00499, expected 1 +- 0.001 (a unit "
                "quaternion)"},
        BadCase{"TransformOfTheOtherMount", "[calibration]\nx_tc = [0, 0, 5, 1, 0, 0, 0]\n",
                "surfgrindd.toml: calibration.x_tc",
                "is set but calibration.mount = \"part_on_robot\" does not use it (it uses x_tw "
                "and x_bc)"},
        BadCase{"TransformOfTheOtherMountWheel",
                "[calibration]\nmount = \"wheel_on_robot\"\nx_tw = [0, 0, 5, 1, 0, 0, 0]\n",
                "surfgrindd.toml: calibration.x_tw",
                "is set but calibration.mount = \"wheel_on_robot\" does not use it (it uses x_bw "
                "and x_tc)"}),
    [](const testing::TestParamInfo<BadCase>& p) { return std::string(p.param.name); });

// ---- The Modbus cell link and the PLC's handshake server --------------------------------------

// A valid modbus-tcp [cell_link], with `extra` keys in the table: a pose as float32 in holding
// registers 0..13 and a force, fz, as an int32 in hundredths of a N (word swapped) in input
// registers 100..101. With `from`, its first occurrence in the map is replaced by `to`.
std::string ModbusToml(const std::string& extra = "", const std::string& from = "",
                       const std::string& to = "") {
  std::string t = "[cell_link]\nkind = \"modbus-tcp\"\nport = 1502\n" + extra +
                  "\n[[cell_link.blocks]]\nstart_address = 0\ncount = 14\n";
  const char* names[] = {"x", "y", "z", "qw", "qx", "qy", "qz"};
  for (int i = 0; i < 7; ++i) {
    t += std::string("\n[[cell_link.blocks.fields]]\nname = \"") + names[i] +
         "\"\noffset = " + std::to_string(2 * i) + "\ntype = \"float32\"\n" +
         (i < 3 ? "unit = \"mm\"\n" : "");
  }
  t += "\n[[cell_link.blocks]]\nstart_address = 100\ncount = 2\nfunction = \"input\"\n"
       "\n[[cell_link.blocks.fields]]\nname = \"fz\"\noffset = 0\ntype = \"int32\"\n"
       "word_order = \"CDAB\"\nscale = 0.01\nunit = \"N\"\n";
  if (!from.empty()) {
    const size_t at = t.find(from);
    EXPECT_NE(at, std::string::npos) << from;
    if (at != std::string::npos) t.replace(at, from.size(), to);
  }
  return t;
}

// The same map over RTU on /dev/ttyUSB0, with `extra` keys.
std::string ModbusRtuToml(const std::string& extra) {
  return ModbusToml("device = \"/dev/ttyUSB0\"\n" + extra, "kind = \"modbus-tcp\"\nport = 1502\n",
                    "kind = \"modbus-rtu\"\n");
}

const std::string kCannelloniPeer =
    "kind = \"cannelloni\"\nremote_address = \"127.0.0.1\"\nremote_port = 9\n";

INSTANTIATE_TEST_SUITE_P(
    Modbus, BadConfig,
    testing::Values(
        // Keys of another kind.
        BadCase{"ModbusKeyUnderCannelloni", "[cell_link]\n" + kCannelloniPeer + "unit_id = 3\n",
                "surfgrindd.toml: cell_link.unit_id",
                "is set but cell_link.kind = \"cannelloni\" does not use it"},
        BadCase{"ModbusMapUnderCannelloni",
                ModbusToml("", "kind = \"modbus-tcp\"\nport = 1502\n", kCannelloniPeer),
                "surfgrindd.toml: cell_link.blocks",
                "is set but cell_link.kind = \"cannelloni\" does not use it"},
        BadCase{"ModbusHostWithoutALink", "[cell_link]\nhost = \"10.0.0.1\"\n",
                "surfgrindd.toml: cell_link.host",
                "is set but no cell link (cell_link.kind = \"\") does not use it"},
        BadCase{"TcpHostUnderRtu", ModbusRtuToml("host = \"10.0.0.1\"\n"),
                "surfgrindd.toml: cell_link.host",
                "is set but cell_link.kind = \"modbus-rtu\" does not use it"},
        BadCase{"SerialKeyUnderTcp", ModbusToml("baud = 9600\n"), "surfgrindd.toml: cell_link.baud",
                "is set but cell_link.kind = \"modbus-tcp\" does not use it"},
        BadCase{"CanBaseIdUnderModbus", ModbusToml("base_id = 0x200\n"),
                "surfgrindd.toml: cell_link.base_id",
                "is set but cell_link.kind = \"modbus-tcp\" does not use it"},
        BadCase{"CanLayoutKeysUnderModbus", ModbusToml("extended_ids = true\n"),
                "surfgrindd.toml: cell_link.extended_ids",
                "is set but cell_link.kind = \"modbus-tcp\" does not use it"},
        BadCase{"CannelloniPeerUnderModbus", ModbusToml("remote_port = 9\n"),
                "surfgrindd.toml: cell_link.remote_port",
                "is set but cell_link.kind = \"modbus-tcp\" does not use it"},
        BadCase{"ReplayFileUnderSocketcan",
                "[cell_link]\nkind = \"socketcan\"\nchannel = \"can0\"\nfile = \"x.log\"\n",
                "surfgrindd.toml: cell_link.file",
                "is set but cell_link.kind = \"socketcan\" does not use it"},
        BadCase{"ReplayWithoutFile", "[cell_link]\nkind = \"replay\"\n",
                "surfgrindd.toml: cell_link.file",
                "is empty but cell_link.kind is \"replay\"; name the candump -L log to play"},
        BadCase{"ReplayOfAMissingLog", "[cell_link]\nkind = \"replay\"\nfile = \"no/such.log\"\n",
                "surfgrindd.toml: cell_link.file",
                "names " + (Dir() / "no/such.log").string() + ", which does not exist"},
        BadCase{"LoopbackWithoutChannel", "[cell_link]\nkind = \"loopback\"\n",
                "surfgrindd.toml: cell_link.channel",
                "is empty but cell_link.kind is \"loopback\"; name the in-process bus"},
        // Enumerations the register map's parsers refuse.
        BadCase{"FieldType", ModbusToml("", "type = \"int32\"", "type = \"float\""),
                "surfgrindd.toml: cell_link.blocks[1].fields[0].type",
                "must be \"int16\", \"uint16\", \"int32\", \"uint32\" or \"float32\", got "
                "\"float\""},
        BadCase{"FieldWordOrder", ModbusToml("", "word_order = \"CDAB\"", "word_order = \"CDBA\""),
                "surfgrindd.toml: cell_link.blocks[1].fields[0].word_order",
                "must be \"ABCD\", \"CDAB\", \"BADC\" or \"DCBA\", got \"CDBA\""},
        BadCase{"BlockFunction", ModbusToml("", "function = \"input\"", "function = \"coils\""),
                "surfgrindd.toml: cell_link.blocks[1].function",
                "must be \"holding\" (FC3) or \"input\" (FC4), got \"coils\""},
        BadCase{"PoseFrame", ModbusToml("pose_frame = \"base\"\n"),
                "surfgrindd.toml: cell_link.pose_frame",
                "must be \"tool\" or \"flange\", got \"base\""},
        BadCase{"Parity", ModbusRtuToml("parity = \"X\"\n"), "surfgrindd.toml: cell_link.parity",
                "must be \"N\", \"E\" or \"O\" (none, even, odd), got \"X\""},
        // PollerConfig::Validate and BlockConfig::Validate, named by the config key.
        BadCase{"FieldBeyondTheBlock", ModbusToml("", "offset = 12", "offset = 13"),
                "surfgrindd.toml: cell_link.blocks[0].fields[6].offset",
                "13: the float32 needs registers 13..14, beyond the block of 14 registers"},
        BadCase{"FieldsOverlap", ModbusToml("", "offset = 12", "offset = 10"),
                "surfgrindd.toml: cell_link.blocks[0].fields[6].offset",
                "10: register 10 is also used by fields[5] ('qy')"},
        BadCase{"BlockOverOneRead", ModbusToml("", "count = 14", "count = 126"),
                "surfgrindd.toml: cell_link.blocks[0].count",
                "126 is outside 1..125 (one read returns at most 125 registers)"},
        BadCase{"BlockPastTheLastAddress",
                ModbusToml("", "start_address = 100", "start_address = 65535"),
                "surfgrindd.toml: cell_link.blocks[1].count",
                "the block 65535..65536 runs past the last address 65535"},
        BadCase{"FieldNameInTwoBlocks", ModbusToml("", "name = \"fz\"", "name = \"x\""),
                "surfgrindd.toml: cell_link.blocks[1].fields[0].name",
                "'x' is already used by another block"},
        BadCase{"FieldName", ModbusToml("", "name = \"fz\"", "name = \"Fz\""),
                "surfgrindd.toml: cell_link.blocks[1].fields[0].name",
                "'Fz' is not a name of [a-z0-9_]+"},
        BadCase{"PoseIncomplete", ModbusToml("", "name = \"qz\"", "name = \"q4\""),
                "surfgrindd.toml: cell_link.blocks",
                "a pose needs x, y, z, qw, qx, qy, qz; missing qz"},
        BadCase{"PoseUnit", ModbusToml("", "unit = \"mm\"", "unit = \"cm\""),
                "surfgrindd.toml: cell_link.blocks[0].fields[0].unit",
                "'cm' for pose field 'x', expected 'mm'"},
        BadCase{"ZeroScale", ModbusToml("", "scale = 0.01", "scale = 0"),
                "surfgrindd.toml: cell_link.blocks[1].fields[0].scale",
                "0 is not a finite, non-zero factor"},
        BadCase{"NanScale", ModbusToml("", "scale = 0.01", "scale = nan"),
                "surfgrindd.toml: cell_link.blocks[1].fields[0].scale",
                "nan is not a finite, non-zero factor"},
        BadCase{"NoBlocks", "[cell_link]\nkind = \"modbus-tcp\"\n",
                "surfgrindd.toml: cell_link.blocks", "empty: nothing to poll"},
        BadCase{"NeitherPoseNorForce",
                "[cell_link]\nkind = \"modbus-tcp\"\n[[cell_link.blocks]]\nstart_address = 0\n"
                "count = 1\n[[cell_link.blocks.fields]]\nname = \"temp\"\noffset = 0\n"
                "type = \"int16\"\n",
                "surfgrindd.toml: cell_link.blocks",
                "the map has neither a pose (fields x, y, z, qw, qx, qy, qz) nor a force (field "
                "fz): live mode would get nothing from it"},
        BadCase{"ResponseTimeoutZero", ModbusToml("response_timeout_ms = 0\n"),
                "surfgrindd.toml: cell_link.response_timeout_ms", "0 ms is outside 1..10000 ms"},
        BadCase{"ByteTimeoutTooLong", ModbusToml("byte_timeout_ms = 10001\n"),
                "surfgrindd.toml: cell_link.byte_timeout_ms", "10001 ms is outside 1..10000 ms"},
        BadCase{"ReconnectMaxBelowMin",
                ModbusToml("reconnect_min_ms = 100\nreconnect_max_ms = 50\n"),
                "surfgrindd.toml: cell_link.reconnect_max_ms", "50 ms is outside 100..600000 ms"},
        BadCase{"ReconnectMinZero", ModbusToml("reconnect_min_ms = 0\n"),
                "surfgrindd.toml: cell_link.reconnect_min_ms", "0 ms is outside 1..60000 ms"},
        BadCase{"RateOverTheController", ModbusToml("rate_hz = 300\n"),
                "surfgrindd.toml: cell_link.rate_hz", "300 is outside (0, 250] Hz"},
        BadCase{"RateZero", ModbusToml("rate_hz = 0.0\n"), "surfgrindd.toml: cell_link.rate_hz",
                "0 is outside (0, 250] Hz"},
        BadCase{"RateNotANumber", ModbusToml("rate_hz = \"fast\"\n"),
                "surfgrindd.toml: cell_link.rate_hz", "must be a number, got a string"},
        BadCase{"StalePeriodsZero", ModbusToml("stale_periods = 0\n"),
                "surfgrindd.toml: cell_link.stale_periods", "0 is outside 1..1000"},
        BadCase{"RealtimePriorityOver99", ModbusToml("realtime_priority = 100\n"),
                "surfgrindd.toml: cell_link.realtime_priority",
                "100 is outside 0..99 (0: normal priority, 1..99: SCHED_FIFO)"},
        BadCase{"UnitIdOverTcp", ModbusToml("unit_id = 256\n"),
                "surfgrindd.toml: cell_link.unit_id", "256 is outside 0..255"},
        BadCase{"TcpPortZero", ModbusToml("", "port = 1502", "port = 0"),
                "surfgrindd.toml: cell_link.port", "0 is outside 1..65535"},
        BadCase{"TcpHostName", ModbusToml("host = \"plc.local\"\n"),
                "surfgrindd.toml: cell_link.host", "'plc.local' is not an IPv4 address"},
        BadCase{"RtuWithoutDevice",
                ModbusToml("", "kind = \"modbus-tcp\"\nport = 1502\n", "kind = \"modbus-rtu\"\n"),
                "surfgrindd.toml: cell_link.device",
                "empty: RTU needs a serial device (/dev/ttyUSB0)"},
        BadCase{"RtuDataBits", ModbusRtuToml("data_bits = 9\n"),
                "surfgrindd.toml: cell_link.data_bits", "9 is outside 5..8"},
        BadCase{"RtuStopBits", ModbusRtuToml("stop_bits = 3\n"),
                "surfgrindd.toml: cell_link.stop_bits", "3 is not 1 or 2"},
        BadCase{"RtuBaud", ModbusRtuToml("baud = 0\n"), "surfgrindd.toml: cell_link.baud",
                "0 is not a positive baud rate"},
        BadCase{"RtuUnitIdZero", ModbusRtuToml("unit_id = 0\n"),
                "surfgrindd.toml: cell_link.unit_id", "0 is outside 1..247 (RTU)"},
        BadCase{"UnitIdBeyondAnInt", ModbusToml("unit_id = 99999999999\n"),
                "surfgrindd.toml: cell_link.unit_id", "must be <= 2147483647, got 99999999999"},
        // The shape of [[cell_link.blocks]] in the file.
        BadCase{"BlocksAsOneTable",
                "[cell_link]\nkind = \"modbus-tcp\"\n[cell_link.blocks]\ncount = 1\n",
                "surfgrindd.toml: cell_link.blocks",
                "must be an array of tables ([[cell_link.blocks]] start_address, count, function, "
                "fields), got a table"},
        BadCase{"BlocksAsValues", "[cell_link]\nkind = \"modbus-tcp\"\nblocks = [1, 2]\n",
                "surfgrindd.toml: cell_link.blocks[0]",
                "must be a table (start_address, count, function, fields), got an integer"},
        BadCase{"BlockUnknownKey",
                ModbusToml("", "start_address = 100", "start_adress = 100\nstart_address = 100"),
                "surfgrindd.toml: cell_link.blocks[1].start_adress",
                "unknown key; did you mean start_address?"},
        BadCase{"BlockWithoutCount", ModbusToml("", "count = 2\n", ""),
                "surfgrindd.toml: cell_link.blocks[1].count", "is missing"},
        BadCase{"BlockCountAsString", ModbusToml("", "count = 2\n", "count = \"2\"\n"),
                "surfgrindd.toml: cell_link.blocks[1].count", "must be an integer, got a string"},
        BadCase{"FieldUnknownKey", ModbusToml("", "unit = \"N\"", "units = \"N\""),
                "surfgrindd.toml: cell_link.blocks[1].fields[0].units",
                "unknown key; did you mean unit?"},
        BadCase{"FieldWithoutType", ModbusToml("", "type = \"int32\"\n", ""),
                "surfgrindd.toml: cell_link.blocks[1].fields[0].type", "is missing"},
        BadCase{"FieldScaleAsString", ModbusToml("", "scale = 0.01", "scale = \"0.01\""),
                "surfgrindd.toml: cell_link.blocks[1].fields[0].scale",
                "must be a number, got a string"},
        // [modbus_server]: HandshakeServerConfig::Validate, named by the config key.
        BadCase{"ModbusServerPort", "[modbus_server]\nport = 70000\n",
                "surfgrindd.toml: modbus_server.port", "70000 is outside 0..65535"},
        BadCase{"ModbusServerMaxClients", "[modbus_server]\nmax_clients = 0\n",
                "surfgrindd.toml: modbus_server.max_clients", "0 is outside 1..64"},
        BadCase{"ModbusServerHeartbeat", "[modbus_server]\nheartbeat_period_ms = 5\n",
                "surfgrindd.toml: modbus_server.heartbeat_period_ms",
                "5 ms is outside 10..10000 ms"},
        BadCase{"ModbusServerPlcHeartbeat", "[modbus_server]\nplc_heartbeat_period_ms = 20000\n",
                "surfgrindd.toml: modbus_server.plc_heartbeat_period_ms",
                "20000 ms is outside 10..10000 ms"},
        BadCase{"ModbusServerPlcStale", "[modbus_server]\nplc_stale_periods = 101\n",
                "surfgrindd.toml: modbus_server.plc_stale_periods", "101 is outside 1..100"},
        BadCase{"ModbusServerFrameTimeout", "[modbus_server]\nframe_timeout_ms = 1\n",
                "surfgrindd.toml: modbus_server.frame_timeout_ms", "1 ms is outside 10..60000 ms"},
        BadCase{"ModbusServerIdleTimeout", "[modbus_server]\nidle_timeout_ms = 50\n",
                "surfgrindd.toml: modbus_server.idle_timeout_ms",
                "50 ms is outside 100..86400000 ms"},
        BadCase{"ModbusServerWordOrder", "[modbus_server]\nword_order = \"ABDC\"\n",
                "surfgrindd.toml: modbus_server.word_order",
                "must be \"ABCD\", \"CDAB\", \"BADC\" or \"DCBA\", got \"ABDC\""},
        BadCase{"ModbusServerBindName", "[modbus_server]\nbind_address = \"localhost\"\n",
                "surfgrindd.toml: modbus_server.bind_address",
                "'localhost' is not an IPv4 address"},
        BadCase{"ModbusServerBeyondLoopback",
                "[modbus_server]\nenabled = true\nbind_address = \"0.0.0.0\"\n",
                "surfgrindd.toml: modbus_server.bind_address",
                "\"0.0.0.0\" is beyond loopback; Modbus TCP has no authentication, so anyone who "
                "reaches the port could validate and release programs. To serve the PLC there "
                "anyway (an isolated cell network), set server.allow_insecure_remote = true or "
                "pass --allow-insecure-remote"},
        BadCase{"ModbusServerOnTheMetricsPort", "[modbus_server]\nenabled = true\nport = 9464\n",
                "surfgrindd.toml: modbus_server.port",
                "9464 is the port of metrics.listen (\"127.0.0.1:9464\"); the Modbus server needs "
                "a port of its own"},
        BadCase{"ModbusServerEnabledAsString", "[modbus_server]\nenabled = \"yes\"\n",
                "surfgrindd.toml: modbus_server.enabled",
                "must be a boolean (true or false), got a string"},
        BadCase{"ModbusServerUnknownKey", "[modbus_server]\nenable = true\n",
                "surfgrindd.toml: modbus_server.enable", "unknown key; did you mean enabled?"}),
    [](const testing::TestParamInfo<BadCase>& p) { return std::string(p.param.name); });

TEST(DaemonConfig, ModbusCellLinkIsReadAsWrittenAndBecomesThePollersConfig) {
  const DaemonConfig c = ParseAndValidate(ModbusToml(
      "host = \"127.0.0.2\"\nunit_id = 9\nrate_hz = 250\nresponse_timeout_ms = 3\n"
      "byte_timeout_ms = 2\nreconnect_min_ms = 10\nreconnect_max_ms = 400\nstale_periods = 8\n"
      "pose_frame = \"flange\"\n"));
  EXPECT_EQ(c.cell_link_kind, "modbus-tcp");
  ASSERT_EQ(c.cell_link_blocks.size(), 2u);
  EXPECT_EQ(c.cell_link_blocks[0].start_address, 0);
  EXPECT_EQ(c.cell_link_blocks[0].count, 14);
  EXPECT_EQ(c.cell_link_blocks[0].function, "holding");  // the default
  ASSERT_EQ(c.cell_link_blocks[0].fields.size(), 7u);
  EXPECT_EQ(c.cell_link_blocks[0].fields[3], (ModbusField{"qw", 6, "float32", "ABCD", 1.0, ""}));
  EXPECT_EQ(c.cell_link_blocks[1].fields,
            (std::vector<ModbusField>{{"fz", 0, "int32", "CDAB", 0.01, "N"}}));

  namespace mb = drivers::modbus;
  const mb::PollerConfig p = ModbusPollerConfigOf(c);
  EXPECT_EQ(p.transport, mb::Transport::kTcp);
  EXPECT_EQ(p.host, "127.0.0.2");
  EXPECT_EQ(p.port, 1502);
  EXPECT_EQ(p.unit_id, 9);
  EXPECT_EQ(p.rate_hz, 250.0);
  EXPECT_EQ(p.response_timeout, std::chrono::milliseconds(3));
  EXPECT_EQ(p.byte_timeout, std::chrono::milliseconds(2));
  EXPECT_EQ(p.reconnect_min, std::chrono::milliseconds(10));
  EXPECT_EQ(p.reconnect_max, std::chrono::milliseconds(400));
  EXPECT_EQ(p.stale_periods, 8);
  EXPECT_EQ(p.pose_frame, drivers::PoseFrame::kFlange);
  ASSERT_EQ(p.blocks.size(), 2u);
  EXPECT_EQ(p.blocks[1].start_address, 100);
  EXPECT_EQ(p.blocks[1].count, 2);
  EXPECT_EQ(p.blocks[1].function, mb::RegisterFunction::kInput);
  ASSERT_EQ(p.blocks[1].fields.size(), 1u);
  EXPECT_EQ(p.blocks[1].fields[0].type, mb::ValueType::kInt32);
  EXPECT_EQ(p.blocks[1].fields[0].word_order, mb::WordOrder::kCDAB);
  EXPECT_EQ(p.blocks[1].fields[0].scale, 0.01);
  EXPECT_EQ(p.blocks[1].fields[0].unit, "N");
  EXPECT_EQ(p.blocks[0].fields[0].type, mb::ValueType::kFloat32);
  EXPECT_EQ(p.blocks[0].fields[0].word_order, mb::WordOrder::kABCD);

  // The RTU keys, and the defaults (PollerConfig's own).
  const DaemonConfig r = ParseAndValidate(
      ModbusRtuToml("baud = 9600\nparity = \"O\"\ndata_bits = 7\nstop_bits = 2\nrs485 = true\n"));
  const mb::PollerConfig q = ModbusPollerConfigOf(r);
  EXPECT_EQ(q.transport, mb::Transport::kRtu);
  EXPECT_EQ(q.device, "/dev/ttyUSB0");
  EXPECT_EQ(q.baud, 9600);
  EXPECT_EQ(q.parity, 'O');
  EXPECT_EQ(q.data_bits, 7);
  EXPECT_EQ(q.stop_bits, 2);
  EXPECT_TRUE(q.rs485);
  const mb::PollerConfig defaults;
  EXPECT_EQ(q.unit_id, defaults.unit_id);
  EXPECT_EQ(q.rate_hz, defaults.rate_hz);
  EXPECT_EQ(q.response_timeout, defaults.response_timeout);
  EXPECT_EQ(q.byte_timeout, defaults.byte_timeout);
  EXPECT_EQ(q.reconnect_min, defaults.reconnect_min);
  EXPECT_EQ(q.reconnect_max, defaults.reconnect_max);
  EXPECT_EQ(q.stale_periods, defaults.stale_periods);
  EXPECT_EQ(q.pose_frame, defaults.pose_frame);
  // Not a Modbus kind: no poller config.
  const Error e = ErrorOf([] { ModbusPollerConfigOf(DaemonConfig{}); });
  EXPECT_EQ(e.where(), "cell_link.kind");
  EXPECT_EQ(e.reason(), "\"\" is not a Modbus kind (\"modbus-tcp\", \"modbus-rtu\")");
}

TEST(DaemonConfig, ModbusServerIsTheHandshakeServersConfig) {
  namespace mb = drivers::modbus;
  // The defaults are HandshakeServerConfig's.
  const mb::HandshakeServerConfig d = ModbusServerConfigOf(DaemonConfig{});
  const mb::HandshakeServerConfig hd;
  EXPECT_FALSE(DaemonConfig{}.modbus_server_enabled);
  EXPECT_EQ(d.bind_address, hd.bind_address);
  EXPECT_EQ(d.port, hd.port);
  EXPECT_EQ(d.max_clients, hd.max_clients);
  EXPECT_EQ(d.word_order, hd.word_order);
  EXPECT_EQ(d.heartbeat_period, hd.heartbeat_period);
  EXPECT_EQ(d.plc_heartbeat_period, hd.plc_heartbeat_period);
  EXPECT_EQ(d.plc_stale_periods, hd.plc_stale_periods);
  EXPECT_EQ(d.frame_timeout, hd.frame_timeout);
  EXPECT_EQ(d.idle_timeout, hd.idle_timeout);
  const DaemonConfig c = ParseAndValidate(
      "[modbus_server]\nenabled = true\nport = 1502\nmax_clients = 2\nword_order = \"DCBA\"\n"
      "heartbeat_period_ms = 20\nplc_heartbeat_period_ms = 250\nplc_stale_periods = 4\n"
      "frame_timeout_ms = 100\nidle_timeout_ms = 0\n");
  const mb::HandshakeServerConfig s = ModbusServerConfigOf(c);
  EXPECT_EQ(s.bind_address, "127.0.0.1");
  EXPECT_EQ(s.port, 1502);
  EXPECT_EQ(s.max_clients, 2);
  EXPECT_EQ(s.word_order, mb::WordOrder::kDCBA);
  EXPECT_EQ(s.heartbeat_period, std::chrono::milliseconds(20));
  EXPECT_EQ(s.plc_heartbeat_period, std::chrono::milliseconds(250));
  EXPECT_EQ(s.plc_stale_periods, 4);
  EXPECT_EQ(s.frame_timeout, std::chrono::milliseconds(100));
  EXPECT_EQ(s.idle_timeout, std::chrono::milliseconds(0));
  EXPECT_EQ(ReloadableDiff(DaemonConfig{}, c).need_restart.size(), 9u);  // all but bind_address
}

TEST(DaemonConfig, ModbusServerBeyondLoopbackNeedsTheInsecureOptionAndIsWarnedAbout) {
  const std::string server = "[modbus_server]\nenabled = true\nbind_address = \"0.0.0.0\"\n";
  const DaemonConfig c =
      ParseAndValidate("[server]\nallow_insecure_remote = true\n" + server + "port = 1502\n");
  const std::vector<std::string> warnings = Warnings(c);
  EXPECT_NE(std::find(warnings.begin(), warnings.end(),
                      "modbus_server.bind_address 0.0.0.0 is beyond loopback: whoever reaches port "
                      "1502 can validate and release programs (Modbus TCP has no authentication; "
                      "server.allow_insecure_remote)"),
            warnings.end());
  // The option is in use, even with the API on loopback.
  for (const std::string& w : warnings) {
    EXPECT_EQ(w.find("server.allow_insecure_remote has no effect"), std::string::npos) << w;
  }
  // The flag does it too.
  const fs::path file = WriteFile("modbus/remote.toml", server + "port = 1502\n");
  Flags flags;
  flags.config_file = file;
  flags.allow_insecure_remote = true;
  EXPECT_NO_THROW(Resolve(flags));
  // Disabled, the address is not served: nothing to refuse.
  EXPECT_NO_THROW(ParseAndValidate("[modbus_server]\nbind_address = \"0.0.0.0\"\n"));
}

TEST(DaemonConfig, CellLinkAndCalibrationAreReadAsWritten) {
  const DaemonConfig c = ParseAndValidate(
      "[cell_link]\nkind = \"cannelloni\"\nlocal_address = \"127.0.0.1\"\nlocal_port = 20000\n"
      "remote_address = \"127.0.0.1\"\nremote_port = 20001\nbase_id = 0x200\n"
      "[calibration]\nmount = \"wheel_on_robot\"\nx_bw = [100, 0, -5.5, 0, 0, 0, 1]\n"
      "x_tc = [0, 0, 125, 0.70710678, 0.70710678, 0, 0]\n");
  EXPECT_EQ(c.cell_link_kind, "cannelloni");
  EXPECT_EQ(c.cell_link_local_address, "127.0.0.1");
  EXPECT_EQ(c.cell_link_local_port, 20000);
  EXPECT_EQ(c.cell_link_remote_address, "127.0.0.1");
  EXPECT_EQ(c.cell_link_remote_port, 20001);
  EXPECT_EQ(c.cell_link_base_id, 0x200);
  EXPECT_FALSE(c.cell_link_extended_ids);
  EXPECT_EQ(c.cell_link_max_counter_step, 15);
  EXPECT_EQ(c.calibration_mount, "wheel_on_robot");
  EXPECT_EQ(c.calibration_x_bw, (DaemonConfig::Transform{100, 0, -5.5, 0, 0, 0, 1}));
  EXPECT_EQ(c.calibration_x_tc[3], 0.70710678);  // within 1e-3 of unit: taken as written
  EXPECT_EQ(c.calibration_x_tw, DaemonConfig::kIdentity);
  // 29-bit ids: a base past 11 bits is then fine, and the counter step as given.
  const DaemonConfig x = ParseAndValidate(
      "[cell_link]\nkind = \"loopback\"\nchannel = \"cell\"\nextended_ids = true\n"
      "base_id = 0x18FF0000\nmax_counter_step = 3\n");
  EXPECT_TRUE(x.cell_link_extended_ids);
  EXPECT_EQ(x.cell_link_base_id, 0x18FF0000);
  EXPECT_EQ(x.cell_link_max_counter_step, 3);
  // The defaults: no cell link, the part on the robot, identity transforms, base 0x120.
  const DaemonConfig d;
  EXPECT_EQ(d.cell_link_kind, "");
  EXPECT_EQ(d.cell_link_base_id, 0x120);
  EXPECT_EQ(d.calibration_mount, "part_on_robot");
  EXPECT_EQ(d.calibration_x_bc, DaemonConfig::kIdentity);
}

TEST(DaemonConfig, CellLinkAndCalibrationNeedARestart) {
  DaemonConfig next;
  next.cell_link_kind = "loopback";
  next.calibration_x_bc = {0, 0, 10, 1, 0, 0, 0};
  const ReloadPlan plan = ReloadableDiff(DaemonConfig{}, next);
  EXPECT_TRUE(plan.applied.empty());
  EXPECT_EQ(plan.need_restart, (std::vector<std::string>{"cell_link.kind", "calibration.x_bc"}));
  const DaemonConfig effective = ApplyReload(DaemonConfig{}, next);
  EXPECT_EQ(effective, DaemonConfig{});
}

TEST(DaemonConfig, SyntaxErrorsGiveFileLineAndColumn) {
  struct Case {
    std::string toml;
    int line;
  };
  for (const Case& c :
       {Case{"[server]\nlisten = 127.0.0.1:50051\n", 2},
        Case{"[server]\nreflection = true\n\n[workers]\nthreads = 1\nthreads = 2\n", 6},
        Case{"[server\n", 1}, Case{"[log]\nlevel = \"info\n", 2}}) {
    const Error e = ErrorOf([&] { ParseConfig(c.toml, "surfgrindd.toml"); });
    EXPECT_EQ(e.code(), ErrorCode::kInvalidArgument) << c.toml;
    const std::string prefix = "surfgrindd.toml:" + std::to_string(c.line) + ":";
    EXPECT_EQ(e.where().substr(0, prefix.size()), prefix) << c.toml;
    // A column follows: a positive number and nothing else.
    const std::string column = e.where().substr(prefix.size());
    EXPECT_FALSE(column.empty());
    EXPECT_TRUE(std::all_of(column.begin(), column.end(), ::isdigit)) << e.where();
    EXPECT_EQ(e.reason().rfind("TOML syntax error: ", 0), 0u) << e.reason();
  }
}

TEST(DaemonConfig, MissingConfigFileIsNotFound) {
  const Error e = ErrorOf([] { LoadConfig(Dir() / "absent.toml"); });
  EXPECT_EQ(e.code(), ErrorCode::kNotFound);
  EXPECT_EQ(e.where(), (Dir() / "absent.toml").string());
  EXPECT_EQ(e.reason(), "the config file does not exist");
}

TEST(DaemonConfig, RemoteListenerIsAllowedWithTlsAndTokensOrTheExplicitFlag) {
  EXPECT_NO_THROW(ParseAndValidate("[server]\nlisten = \"0.0.0.0:50051\"\n" + Tls() +
                                   Token("a", "viewer", kSecretA)));
  EXPECT_NO_THROW(
      ParseAndValidate("[server]\nlisten = \"0.0.0.0:50051\"\nallow_insecure_remote = true\n"));
  // Loopback and unix sockets need neither.
  EXPECT_NO_THROW(ParseAndValidate("[server]\nlisten = \"[::1]:0\"\n"));
  EXPECT_NO_THROW(ParseAndValidate("[server]\nlisten = \"unix:/run/surfgrind/api.sock\"\n"));
}

TEST(DaemonConfig, MtlsAndTokensFileAreAccepted) {
  const fs::path tokens =
      WriteFile("ok/tokens.toml",
                std::string("[[tokens]]\nname = \"plc\"\nrole = \"controller\"\ntoken = \"") +
                    kSecretC + "\"\n");
  const DaemonConfig c =
      ParseAndValidate(Tls() + "client_ca_file = \"" + WriteFile("ok/ca.crt", kCert).string() +
                       "\"\n[auth]\ntokens_file = \"" + tokens.string() + "\"\n");
  ASSERT_EQ(c.file_tokens.size(), 1u);
  EXPECT_EQ(c.file_tokens[0], (TokenEntry{"plc", kSecretC, Role::kController}));
  EXPECT_TRUE(c.tokens.empty());
  EXPECT_TRUE(AuthRequired(c));
}

// ---- Flags ------------------------------------------------------------------------------------

// Parses argv with the daemon's flags, as its main does.
Flags ParseFlags(std::vector<std::string> args) {
  CLI::App app("surfgrindd");
  Flags flags;
  AddFlags(app, flags);
  args.insert(args.begin(), "surfgrindd");
  std::vector<char*> argv;
  for (std::string& a : args) argv.push_back(a.data());
  app.parse(static_cast<int>(argv.size()), argv.data());
  return flags;
}

TEST(DaemonConfig, FlagsOverrideTheFile) {
  fs::create_directories(Dir() / "flags/release");
  const fs::path file = WriteFile("flags/surfgrindd.toml",
                                  "[server]\nlisten = \"127.0.0.1:7000\"\n[workers]\nthreads = 4\n"
                                  "queue_capacity = 7\n[log]\nlevel = \"warn\"\n");
  const DaemonConfig c = Resolve(ParseFlags(
      {"--config", file.string(), "--listen", "unix:/tmp/sg.sock", "--workers", "2", "--store",
       "relative/store", "--metrics-listen", "", "--log-format", "json", "--release-link",
       "directory", "--release-dir", (Dir() / "flags/release").string()}));
  EXPECT_EQ(c.listen, "unix:/tmp/sg.sock");                       // flag over file
  EXPECT_EQ(c.workers, 2);                                        // flag over file
  EXPECT_EQ(c.queue_capacity, 7);                                 // file, no flag
  EXPECT_EQ(c.log_level, "warn");                                 // file, no flag
  EXPECT_EQ(c.log_format, "json");                                // flag over default
  EXPECT_EQ(c.metrics_listen, "");                                // "" turns metrics off
  EXPECT_EQ(c.store_dir, fs::current_path() / "relative/store");  // against the working dir
  EXPECT_EQ(c.release_link, "directory");
  EXPECT_EQ(c.release_dir, Dir() / "flags/release");
  // --print-config says which keys flags set, and still parses.
  const std::string printed = ToToml(c);
  EXPECT_NE(printed.find("listen = \"unix:/tmp/sg.sock\"  # set by --listen"), std::string::npos)
      << printed;
  EXPECT_EQ(ParseConfig(printed, "printed.toml"), c);
}

TEST(DaemonConfig, WithoutAConfigFileTheDefaultsApply) {
  const Flags flags = ParseFlags({"--check-config"});
  EXPECT_TRUE(flags.check_config);
  EXPECT_FALSE(flags.print_config);
  EXPECT_EQ(Resolve(flags), DaemonConfig{});
  EXPECT_TRUE(ParseFlags({"--print-config"}).print_config);
}

TEST(DaemonConfig, FlagErrorsNameTheFlag) {
  struct Case {
    std::vector<std::string> args;
    std::string where, reason;
  };
  const std::vector<Case> cases = {
      {{"--workers", "-1"}, "--workers", "must be >= 0, got -1"},
      {{"--queue-capacity", "0"}, "--queue-capacity", "must be >= 1, got 0"},
      {{"--log-level", "loud"},
       "--log-level",
       "must be \"trace\", \"debug\", \"info\", \"warn\", \"error\", \"critical\" or \"off\", got "
       "\"loud\""},
      {{"--listen", "0.0.0.0:50051"},
       "--listen",
       "\"0.0.0.0:50051\" " + kNeeds + "TLS and tokens. " + kOpen},
      {{"--release-link", "directory"},
       "release.directory",
       "is empty but release.link is \"directory\"; name the folder the robot controller reads "
       "released programs from"},
      {{"--store", ""}, "--store", "must not be empty (the job store's folder)"},
  };
  for (const Case& c : cases) {
    const Error e = ErrorOf([&] { Resolve(ParseFlags(c.args)); });
    EXPECT_EQ(e.where(), c.where) << c.args[0];
    EXPECT_EQ(e.reason(), c.reason) << c.args[0];
  }
  // A flag fixes what the file got wrong: the file alone is refused, with the flag it is not.
  const fs::path file = WriteFile("fix/surfgrindd.toml", "[server]\nlisten = \"0.0.0.0:50051\"\n");
  const Error e = ErrorOf([&] { Resolve(ParseFlags({"--config", file.string()})); });
  EXPECT_EQ(e.where(), file.string() + ": server.listen");
  EXPECT_NO_THROW(Resolve(ParseFlags({"--config", file.string(), "--listen", "127.0.0.1:0"})));
  EXPECT_TRUE(Resolve(ParseFlags({"--config", file.string(), "--allow-insecure-remote"}))
                  .allow_insecure_remote);
  // CLI11 itself refuses a non-number.
  EXPECT_THROW(ParseFlags({"--workers", "many"}), CLI::ParseError);
}

// ---- Tokens and roles -------------------------------------------------------------------------

DaemonConfig WithTokens() {
  DaemonConfig c;
  c.tokens = {{"alice", kSecretA, Role::kOperator}, {"bob", kSecretB, Role::kViewer}};
  c.file_tokens = {{"plc", kSecretC, Role::kController}};
  return c;
}

TEST(ConfigAuth, FindTokenMapsEachSecretToItsEntry) {
  const DaemonConfig c = WithTokens();
  EXPECT_EQ(FindToken(c, kSecretA), (TokenEntry{"alice", kSecretA, Role::kOperator}));
  EXPECT_EQ(FindToken(c, kSecretB), (TokenEntry{"bob", kSecretB, Role::kViewer}));
  EXPECT_EQ(FindToken(c, kSecretC), (TokenEntry{"plc", kSecretC, Role::kController}));
}

TEST(ConfigAuth, FindTokenRejectsUnknownEmptyAndNearlyRightTokens) {
  const DaemonConfig c = WithTokens();
  const std::string a = kSecretA;
  for (const std::string& guess :
       {std::string(), std::string("x"), a.substr(0, a.size() - 1), a + "0", a + a,
        std::string("0123456789ABCDEF0123456789abcdef"), a.substr(0, 16),
        // the secret repeated to any length must not match by wrap-around
        a.substr(0, 8)}) {
    EXPECT_FALSE(FindToken(c, guess).has_value()) << guess;
  }
  EXPECT_FALSE(FindToken(DaemonConfig{}, kSecretA).has_value());
}

TEST(ConfigAuth, RolesAllowWhatTheExampleConfigDocuments) {
  // viewer: query; operator: query, submit, cancel; controller: query, release.
  struct Row {
    Role role;
    bool query, submit, cancel, release;
  };
  for (const Row& r : {Row{Role::kViewer, true, false, false, false},
                       Row{Role::kOperator, true, true, true, false},
                       Row{Role::kController, true, false, false, true}}) {
    EXPECT_EQ(RoleAllows(r.role, Action::kQuery), r.query) << RoleName(r.role);
    EXPECT_EQ(RoleAllows(r.role, Action::kSubmit), r.submit) << RoleName(r.role);
    EXPECT_EQ(RoleAllows(r.role, Action::kCancel), r.cancel) << RoleName(r.role);
    EXPECT_EQ(RoleAllows(r.role, Action::kRelease), r.release) << RoleName(r.role);
  }
  EXPECT_EQ(ParseRole("operator"), Role::kOperator);
  EXPECT_EQ(ParseRole("Operator"), std::nullopt);
  EXPECT_STREQ(RoleName(Role::kController), "controller");
}

TEST(ConfigAuth, AuthorizeSeparatesUnknownCallersFromForbiddenActions) {
  using S = AuthDecision::Status;
  const DaemonConfig c = WithTokens();
  EXPECT_EQ(Authorize(c, "", Action::kQuery).status, S::kUnauthenticated);
  EXPECT_EQ(Authorize(c, "not-a-known-token-at-all", Action::kQuery).status, S::kUnauthenticated);
  const AuthDecision submit = Authorize(c, kSecretA, Action::kSubmit);
  EXPECT_EQ(submit.status, S::kAllowed);
  EXPECT_EQ(submit.caller, "alice");
  const AuthDecision release = Authorize(c, kSecretA, Action::kRelease);
  EXPECT_EQ(release.status, S::kPermissionDenied);
  EXPECT_EQ(release.reason, "'alice' has the role operator, which may not release");
  EXPECT_EQ(Authorize(c, kSecretC, Action::kRelease).status, S::kAllowed);
  EXPECT_EQ(Authorize(c, kSecretC, Action::kSubmit).status, S::kPermissionDenied);
  EXPECT_EQ(Authorize(c, kSecretB, Action::kCancel).status, S::kPermissionDenied);
  // The loopback development mode: no tokens, everyone may do everything.
  const AuthDecision dev = Authorize(DaemonConfig{}, "", Action::kRelease);
  EXPECT_EQ(dev.status, S::kAllowed);
  EXPECT_EQ(dev.caller, "anonymous");
}

// ---- Addresses --------------------------------------------------------------------------------

TEST(ConfigListenAddress, IsLoopbackOnlyForLoopbackAddressesAndUnixSockets) {
  for (const char* a : {"127.0.0.1:50051", "127.1.2.3:0", "localhost:1", "LocalHost:1",
                        "[::1]:50051", "[0:0:0:0:0:0:0:1]:1", "[::ffff:127.0.0.1]:1",
                        "unix:/run/sg.sock", "unix:///run/sg.sock", "unix:relative.sock"}) {
    EXPECT_TRUE(IsLoopback(a)) << a;
  }
  for (const char* a : {"0.0.0.0:50051", "[::]:50051", "10.0.0.5:50051", "128.0.0.1:1",
                        "126.255.255.255:1", "myhost:50051", "localhost.example.com:1", "[::2]:1",
                        "[::ffff:10.0.0.1]:1", "127.0.0.1", "127.0.0.1:99999", "", "unix:"}) {
    EXPECT_FALSE(IsLoopback(a)) << a;
  }
}

TEST(ConfigListenAddress, ParsesTheThreeForms) {
  const ListenAddress v4 = ParseListenAddress("192.168.1.20:50051", "k");
  EXPECT_EQ(v4.kind, ListenAddress::Kind::kTcp);
  EXPECT_EQ(v4.host, "192.168.1.20");
  EXPECT_EQ(v4.port, 50051);
  EXPECT_FALSE(v4.ipv6);
  const ListenAddress v6 = ParseListenAddress("[fe80::1]:0", "k");
  EXPECT_EQ(v6.host, "fe80::1");
  EXPECT_TRUE(v6.ipv6);
  EXPECT_EQ(v6.port, 0);
  EXPECT_EQ(ParseListenAddress("unix:///run/sg.sock", "k").path, "/run/sg.sock");
  EXPECT_EQ(ParseListenAddress("unix:/run/sg.sock", "k").kind, ListenAddress::Kind::kUnix);
  EXPECT_EQ(ParseListenAddress("cell-3.plant.example:443", "k").host, "cell-3.plant.example");
  const Error e = ErrorOf([] { ParseListenAddress("unix:/" + std::string(200, 'a'), "--listen"); });
  EXPECT_EQ(e.where(), "--listen");
  EXPECT_NE(e.reason().find("the most a unix socket takes is 107"), std::string::npos);
}

// ---- SIGHUP -----------------------------------------------------------------------------------

TEST(ConfigReload, EachChangedKeyIsClassifiedAsDocumented) {
  const DaemonConfig base;
  const DaemonConfig every = EveryKeySet();
  // One key at a time: that key takes its value from `every`, all others keep the default.
  for (const auto& [key, live] : kDocumentedKeys) {
    DaemonConfig one = base;
    if (key == "server.listen") one.listen = every.listen;
    if (key == "server.allow_insecure_remote") one.allow_insecure_remote = true;
    if (key == "server.max_message_mib") one.max_message_mib = every.max_message_mib;
    if (key == "server.reflection") one.reflection = every.reflection;
    if (key == "server.shutdown_grace_s") one.shutdown_grace_s = every.shutdown_grace_s;
    if (key == "tls.cert_file") one.tls_cert_file = every.tls_cert_file;
    if (key == "tls.key_file") one.tls_key_file = every.tls_key_file;
    if (key == "tls.client_ca_file") one.tls_client_ca_file = every.tls_client_ca_file;
    if (key == "auth.tokens") one.tokens = every.tokens;
    if (key == "auth.tokens_file") one.file_tokens = every.file_tokens;  // contents only
    if (key == "workers.threads") one.workers = every.workers;
    if (key == "workers.queue_capacity") one.queue_capacity = every.queue_capacity;
    if (key == "workers.max_attempts") one.max_attempts = every.max_attempts;
    if (key == "store.directory") one.store_dir = every.store_dir;
    if (key == "store.max_finished_jobs") one.max_finished_jobs = every.max_finished_jobs;
    if (key == "store.max_age_days") one.max_age_days = every.max_age_days;
    if (key == "log.format") one.log_format = every.log_format;
    if (key == "log.level") one.log_level = every.log_level;
    if (key == "log.file") one.log_file = every.log_file;
    if (key == "metrics.listen") one.metrics_listen = every.metrics_listen;
    if (key == "release.link") one.release_link = every.release_link;
    if (key == "release.directory") one.release_dir = every.release_dir;
    if (key == "limits.max_program_points") one.max_program_points = every.max_program_points;
    if (key == "limits.max_upload_mib") one.max_upload_mib = every.max_upload_mib;
    const DaemonConfig other = EveryOtherKeySet();
    if (key == "cell_link.kind") one.cell_link_kind = every.cell_link_kind;
    if (key == "cell_link.local_address")
      one.cell_link_local_address = every.cell_link_local_address;
    if (key == "cell_link.local_port") one.cell_link_local_port = every.cell_link_local_port;
    if (key == "cell_link.remote_address") {
      one.cell_link_remote_address = every.cell_link_remote_address;
    }
    if (key == "cell_link.remote_port") one.cell_link_remote_port = every.cell_link_remote_port;
    if (key == "cell_link.channel") one.cell_link_channel = other.cell_link_channel;
    if (key == "cell_link.base_id") one.cell_link_base_id = 0x7F8;  // 11-bit: alone, valid
    if (key == "cell_link.extended_ids") one.cell_link_extended_ids = true;
    if (key == "cell_link.max_counter_step") {
      one.cell_link_max_counter_step = every.cell_link_max_counter_step;
    }
    const DaemonConfig tcp = EveryModbusTcpKeySet(), rtu = EveryModbusRtuKeySet();
    if (key == "cell_link.file") one.cell_link_file = EveryReplayKeySet().cell_link_file;
    if (key == "cell_link.host") one.cell_link_host = tcp.cell_link_host;
    if (key == "cell_link.port") one.cell_link_port = tcp.cell_link_port;
    if (key == "cell_link.device") one.cell_link_device = rtu.cell_link_device;
    if (key == "cell_link.baud") one.cell_link_baud = rtu.cell_link_baud;
    if (key == "cell_link.parity") one.cell_link_parity = rtu.cell_link_parity;
    if (key == "cell_link.data_bits") one.cell_link_data_bits = rtu.cell_link_data_bits;
    if (key == "cell_link.stop_bits") one.cell_link_stop_bits = rtu.cell_link_stop_bits;
    if (key == "cell_link.rs485") one.cell_link_rs485 = rtu.cell_link_rs485;
    if (key == "cell_link.unit_id") one.cell_link_unit_id = tcp.cell_link_unit_id;
    if (key == "cell_link.rate_hz") one.cell_link_rate_hz = tcp.cell_link_rate_hz;
    if (key == "cell_link.response_timeout_ms") {
      one.cell_link_response_timeout_ms = tcp.cell_link_response_timeout_ms;
    }
    if (key == "cell_link.byte_timeout_ms") {
      one.cell_link_byte_timeout_ms = tcp.cell_link_byte_timeout_ms;
    }
    if (key == "cell_link.reconnect_min_ms") {
      one.cell_link_reconnect_min_ms = tcp.cell_link_reconnect_min_ms;
    }
    if (key == "cell_link.reconnect_max_ms") {
      one.cell_link_reconnect_max_ms = tcp.cell_link_reconnect_max_ms;
    }
    if (key == "cell_link.stale_periods") one.cell_link_stale_periods = tcp.cell_link_stale_periods;
    if (key == "cell_link.realtime_priority") {
      one.cell_link_realtime_priority = tcp.cell_link_realtime_priority;
    }
    if (key == "cell_link.pose_frame") one.cell_link_pose_frame = tcp.cell_link_pose_frame;
    if (key == "cell_link.blocks") one.cell_link_blocks = tcp.cell_link_blocks;
    if (key == "modbus_server.enabled") one.modbus_server_enabled = every.modbus_server_enabled;
    if (key == "modbus_server.bind_address") {
      one.modbus_server_bind_address = every.modbus_server_bind_address;
    }
    if (key == "modbus_server.port") one.modbus_server_port = every.modbus_server_port;
    if (key == "modbus_server.max_clients") {
      one.modbus_server_max_clients = every.modbus_server_max_clients;
    }
    if (key == "modbus_server.word_order") {
      one.modbus_server_word_order = every.modbus_server_word_order;
    }
    if (key == "modbus_server.heartbeat_period_ms") {
      one.modbus_server_heartbeat_period_ms = every.modbus_server_heartbeat_period_ms;
    }
    if (key == "modbus_server.plc_heartbeat_period_ms") {
      one.modbus_server_plc_heartbeat_period_ms = every.modbus_server_plc_heartbeat_period_ms;
    }
    if (key == "modbus_server.plc_stale_periods") {
      one.modbus_server_plc_stale_periods = every.modbus_server_plc_stale_periods;
    }
    if (key == "modbus_server.frame_timeout_ms") {
      one.modbus_server_frame_timeout_ms = every.modbus_server_frame_timeout_ms;
    }
    if (key == "modbus_server.idle_timeout_ms") {
      one.modbus_server_idle_timeout_ms = every.modbus_server_idle_timeout_ms;
    }
    if (key == "calibration.mount") one.calibration_mount = other.calibration_mount;
    if (key == "calibration.x_tw") one.calibration_x_tw = every.calibration_x_tw;
    if (key == "calibration.x_bc") one.calibration_x_bc = every.calibration_x_bc;
    if (key == "calibration.x_bw") one.calibration_x_bw = other.calibration_x_bw;
    if (key == "calibration.x_tc") one.calibration_x_tc = other.calibration_x_tc;
    ASSERT_NE(one, base) << key << ": the test changed nothing";
    const ReloadPlan plan = ReloadableDiff(base, one);
    const std::vector<std::string> expected = {key};
    EXPECT_EQ(plan.applied, live ? expected : std::vector<std::string>{}) << key;
    EXPECT_EQ(plan.need_restart, live ? std::vector<std::string>{} : expected) << key;
  }
  const ReloadPlan none = ReloadableDiff(every, EveryKeySet());
  EXPECT_TRUE(none.applied.empty());
  EXPECT_TRUE(none.need_restart.empty());
}

TEST(ConfigReload, ApplyReloadTakesLiveKeysAndKeepsTheRest) {
  DaemonConfig old_config;
  DaemonConfig new_config;
  new_config.log_level = "debug";
  new_config.queue_capacity = 8;
  new_config.listen = "127.0.0.1:6000";
  new_config.workers = 9;
  const DaemonConfig effective = ApplyReload(old_config, new_config);
  EXPECT_EQ(effective.log_level, "debug");
  EXPECT_EQ(effective.queue_capacity, 8);
  EXPECT_EQ(effective.listen, old_config.listen);
  EXPECT_EQ(effective.workers, old_config.workers);
}

TEST(ConfigReload, RefusesAMixThatWouldOpenTheRunningRemoteListener) {
  // Running: remote with TLS and a token. The new file moves to loopback and drops the token,
  // valid on its own; but the listener stays remote until a restart, and would lose its tokens.
  DaemonConfig old_config = ParseAndValidate("[server]\nlisten = \"0.0.0.0:50051\"\n" + Tls() +
                                             Token("a", "viewer", kSecretA));
  DaemonConfig new_config = ParseAndValidate(Tls());
  const Error e = ErrorOf([&] { ApplyReload(old_config, new_config); });
  EXPECT_EQ(e.where(), "surfgrindd.toml: server.listen");
  EXPECT_EQ(e.reason(),
            "\"0.0.0.0:50051\" " + kNeeds + "tokens. " + kOpen +
                " (after the reload, with server.listen still at the running value until a "
                "restart; the reload is refused, restart to apply the new configuration as a "
                "whole)");
}

// ---- The rest ---------------------------------------------------------------------------------

TEST(DaemonConfig, WarningsNameTheDevelopmentModeAndExposedSecrets) {
  const std::vector<std::string> dev = Warnings(DaemonConfig{});
  ASSERT_EQ(dev.size(), 1u);
  EXPECT_EQ(dev[0],
            "no auth tokens are configured: every local caller of 127.0.0.1:50051 has every role "
            "(loopback development mode)");
  DaemonConfig c = WithTokens();
  c.file_tokens.clear();
  EXPECT_TRUE(Warnings(c).empty());
  c.tokens_file = WriteFile("warn/tokens.toml", "x");
  ASSERT_EQ(::chmod(c.tokens_file.c_str(), 0644), 0);
  ASSERT_EQ(Warnings(c).size(), 1u);
  EXPECT_NE(Warnings(c)[0].find("is readable by every user"), std::string::npos);
  ASSERT_EQ(::chmod(c.tokens_file.c_str(), 0640), 0);
  EXPECT_TRUE(Warnings(c).empty());
}

TEST(DaemonConfig, EffectiveWorkersIsOnePerCoreForZero) {
  DaemonConfig c;
  c.workers = 3;
  EXPECT_EQ(EffectiveWorkers(c), 3);
  c.workers = 0;
  EXPECT_EQ(EffectiveWorkers(c),
            std::max(1, static_cast<int>(std::thread::hardware_concurrency())));
}

}  // namespace
}  // namespace surfgrind::config
