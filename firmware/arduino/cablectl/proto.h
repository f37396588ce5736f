// cablectl wire protocol v1 (protocol.md Part 1): CRC, frame encoder, the incremental
// resynchronising decoder of §1.2 and payload pack/unpack for every message type.
//
// Plain C++11 with no Arduino calls: the same file builds for the AVR sketch and for the
// host test harness (firmware/host/harness.cpp). Multi-byte fields are little-endian on the
// wire and are packed byte by byte, so the code does not depend on the CPU's byte order.
#ifndef CABLECTL_PROTO_H
#define CABLECTL_PROTO_H

#include <stddef.h>
#include <stdint.h>

namespace proto {

// The board's channel count C (protocol.md R-CHANNELS): 12 on the Mega 2560, else 6 (the Uno,
// and the host harness). A build may set CABLECTL_CHANNELS itself (1..16).
#ifndef CABLECTL_CHANNELS
#if defined(__AVR_ATmega2560__)
#define CABLECTL_CHANNELS 12
#else
#define CABLECTL_CHANNELS 6
#endif
#endif

const uint8_t PROTOCOL_VERSION = 1;
const uint8_t CHANNELS = CABLECTL_CHANNELS;
// A channel bit mask: u8 on the wire up to 8 channels, u16 from 9.
#if CABLECTL_CHANNELS > 8
typedef uint16_t ChannelMask;
#else
typedef uint8_t ChannelMask;
#endif
const uint8_t MASK_SIZE = sizeof(ChannelMask);
const uint8_t SYNC = 0x7E;
const uint8_t MIN_FRAME_LEN = 6;
const uint8_t FRAME_OVERHEAD = 6;  // LEN, SEQ, TYPE, CRC lo, CRC hi, SYNC
const uint16_t ADC_MAX = 16368;    // 1023 x 16: raw units are 1/16 of an ADC count
// A held soft limit releases once the reading is this far back inside (2 ADC counts); CONFIG
// refuses a soft window (soft_max - soft_min) that is not wider than this.
const uint16_t SOFT_LIMIT_HYSTERESIS = 32;
const int16_t DUTY_MAX = 1000;     // per mille of full scale

// <avr/io.h> of the ATmega2560 names port G's input register PING; this file's PING is the
// message type (the firmware never reads port G).
#ifdef PING
#undef PING
#endif

enum MsgType {
    HELLO = 0x01,
    MOTOR = 0x02,
    CONFIG = 0x03,
    ESTOP = 0x04,
    CLEAR = 0x05,
    PING = 0x06,
    IDENTIFY = 0x81,
    TELEMETRY = 0x82,
    ACK = 0x83,
    NACK = 0x84,
    FAULT = 0x85,
    PONG = 0x86,
};

// Payload sizes N (frame LEN = N + 6).
const uint8_t HELLO_SIZE = 1;
const uint8_t MOTOR_SIZE = 2 * CHANNELS;
const uint8_t CONFIG_SIZE = 9 + 4 * CHANNELS + MASK_SIZE;
const uint8_t ESTOP_SIZE = 0;
const uint8_t CLEAR_SIZE = 0;
const uint8_t PING_SIZE = 4;
const uint8_t IDENTIFY_SIZE = 14;
const uint8_t TELEMETRY_SIZE = 6 + 4 * CHANNELS + 2 * MASK_SIZE;
const uint8_t ACK_SIZE = 2;
const uint8_t NACK_SIZE = 3;
const uint8_t FAULT_SIZE = 8;
const uint8_t PONG_SIZE = 8;
// 64, or the longest frame of this channel count (protocol.md §1.2: a 12-channel CONFIG is 65).
const uint8_t MAX_FRAME_LEN = CONFIG_SIZE + FRAME_OVERHEAD > 64 ? CONFIG_SIZE + FRAME_OVERHEAD : 64;
const uint8_t MAX_PAYLOAD = MAX_FRAME_LEN - FRAME_OVERHEAD;

enum Direction { HOST_TO_BOARD = 0, BOARD_TO_HOST = 1 };

enum FaultCode {
    FAULT_WATCHDOG = 1,
    FAULT_SENSOR_RAIL = 2,
    FAULT_SOFT_LIMIT = 3,
    FAULT_ESTOP = 4,
    FAULT_HW_RESET = 5,
    FAULT_RX_OVERFLOW = 6,
    FAULT_ESTOP_BUTTON = 7,  // the hardware e-stop was pressed (protocol.md §1.5 rule 6)
};
const uint8_t FAULT_CHANNEL_BOARD = 255;

enum NackCode {
    NACK_UNKNOWN_TYPE = 1,
    NACK_BAD_VALUE = 2,
    NACK_NOT_ARMED = 3,
    NACK_ESTOP_LATCHED = 4,
    NACK_VERSION = 5,
};

// TELEMETRY state_flags bits.
const uint8_t FLAG_ESTOP = 0x01;
const uint8_t FLAG_WATCHDOG = 0x02;
const uint8_t FLAG_ARMED = 0x04;
const uint8_t FLAG_ESTOP_BUTTON = 0x10;  // the hardware e-stop is pressed (latest sample)
const uint8_t FLAG_RX_OVERFLOW = 0x08;

// IDENTIFY reset_cause bits (the AVR's MCUSR layout).
const uint8_t RESET_POWER_ON = 0x01;
const uint8_t RESET_EXTERNAL = 0x02;
const uint8_t RESET_BROWN_OUT = 0x04;
const uint8_t RESET_WATCHDOG = 0x08;

// ---------------------------------------------------------------- CRC-16/MCRF4XX

const uint16_t CRC_INIT = 0xFFFF;
uint16_t crc16_update(uint16_t crc, uint8_t byte);
uint16_t crc16(const uint8_t* data, uint8_t len);

// ---------------------------------------------------------------- frames

// Payload size of `type` for frames travelling in `dir`, or -1 when the type is unknown there.
int8_t payload_size(uint8_t type, Direction dir);

// Writes the whole frame (LEN..SYNC) to `out`, which must hold n + 6 bytes; returns LEN.
uint8_t encode_frame(uint8_t* out, uint8_t seq, uint8_t type, const uint8_t* payload, uint8_t n);

// ---------------------------------------------------------------- messages (§1.4)

struct Hello {
    uint8_t protocol_version;
};
struct Motor {
    int16_t duty[CHANNELS];
};
struct Config {
    uint16_t sample_rate_hz;
    uint8_t oversample;
    uint16_t watchdog_ms;
    uint16_t rail_low;
    uint16_t rail_high;
    uint16_t soft_min[CHANNELS];
    uint16_t soft_max[CHANNELS];
    ChannelMask invert_mask;
};
struct Ping {
    uint32_t token;
};
struct Identify {
    uint8_t protocol_version;
    uint32_t build_id;
    uint8_t channel_count;
    uint16_t adc_max;
    uint16_t sample_rate_hz;
    uint8_t oversample;
    uint16_t watchdog_ms;
    uint8_t reset_cause;
};
struct Telemetry {
    uint32_t board_time_us;
    uint16_t raw[CHANNELS];
    int16_t duty[CHANNELS];
    uint8_t state_flags;
    ChannelMask rail_mask;
    ChannelMask limit_mask;
    uint8_t last_motor_seq;
};
struct Ack {
    uint8_t acked_seq;
    uint8_t acked_type;
};
struct Nack {
    uint8_t acked_seq;
    uint8_t acked_type;
    uint8_t code;
};
struct Fault {
    uint8_t code;
    uint8_t channel;
    uint16_t detail;
    uint32_t board_time_us;
};
struct Pong {
    uint32_t token;
    uint32_t board_time_us;
};

// pack_*: write the payload to `p` and return its size. unpack_*: read exactly that size.
uint8_t pack_hello(const Hello& m, uint8_t* p);
uint8_t pack_motor(const Motor& m, uint8_t* p);
uint8_t pack_config(const Config& m, uint8_t* p);
uint8_t pack_ping(const Ping& m, uint8_t* p);
uint8_t pack_identify(const Identify& m, uint8_t* p);
uint8_t pack_telemetry(const Telemetry& m, uint8_t* p);
uint8_t pack_ack(const Ack& m, uint8_t* p);
uint8_t pack_nack(const Nack& m, uint8_t* p);
uint8_t pack_fault(const Fault& m, uint8_t* p);
uint8_t pack_pong(const Pong& m, uint8_t* p);

void unpack_hello(const uint8_t* p, Hello& m);
void unpack_motor(const uint8_t* p, Motor& m);
void unpack_config(const uint8_t* p, Config& m);
void unpack_ping(const uint8_t* p, Ping& m);
void unpack_identify(const uint8_t* p, Identify& m);
void unpack_telemetry(const uint8_t* p, Telemetry& m);
void unpack_ack(const uint8_t* p, Ack& m);
void unpack_nack(const uint8_t* p, Nack& m);
void unpack_fault(const uint8_t* p, Fault& m);
void unpack_pong(const uint8_t* p, Pong& m);

// The CONFIG defaults of §1.4.
void config_defaults(Config& c);
// True when every CONFIG field is inside its §1.4 range (else the board NACKs BAD_VALUE).
bool config_valid(const Config& c);
// True when every |duty| <= 1000.
bool motor_valid(const Motor& m);

// ---------------------------------------------------------------- receiver (§1.2)

struct Counters {
    uint32_t frames;
    uint32_t crc_errors;
    uint32_t malformed;
    uint32_t bytes_skipped;
    uint32_t resyncs;
};

// A frame inside the decoder's buffer: valid until the next push() or poll().
struct FrameView {
    uint8_t seq;
    uint8_t type;
    uint8_t len;
    const uint8_t* payload;  // len - 6 bytes
};

class Decoder {
  public:
    enum Event {
        NONE = 0,          // waiting for more bytes
        FRAME = 1,         // a frame was accepted (step 6)
        UNKNOWN_TYPE = 2,  // step 5 rejected a frame with a good CRC whose TYPE is unknown
    };

    explicit Decoder(Direction dir);
    void reset();

    // Appends one byte. Call poll() until it returns NONE before the next push(); then the
    // buffer always has room (false only if that rule was broken; the byte is lost).
    bool push(uint8_t byte);

    // Runs the §1.2 tests at the buffer head, dropping bytes as they fail, until a frame is
    // accepted (FRAME, `out` set), a good-CRC frame of unknown TYPE was dropped
    // (UNKNOWN_TYPE, `out` describes it; counted malformed like any step-5 failure), or more
    // bytes are needed (NONE).
    Event poll(FrameView& out);

    // Drops the head byte as if a test had failed (counted skipped, in a resync run). Not
    // part of §1.2: the board uses it to flush a receiver stalled on an idle line.
    void drop_head();

    const Counters& counters() const { return counters_; }
    uint8_t pending() const { return count_; }

  private:
    void settle();
    void drop_one();

    // Logical window of at most 64 bytes at buf_[start_ .. start_+count_); the 128-byte
    // store lets a drop be O(1) (start_++) and a push compact only once per 64 drops.
    uint8_t buf_[2 * MAX_FRAME_LEN];
    uint8_t start_;
    uint8_t count_;
    uint8_t consume_;  // LEN of the frame handed out by the last poll(), dropped lazily
    bool in_run_;      // the previous byte left the buffer by being dropped
    Direction dir_;
    Counters counters_;
};

}  // namespace proto

#endif  // CABLECTL_PROTO_H
