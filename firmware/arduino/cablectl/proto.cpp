// cablectl wire protocol v1: see proto.h and protocol.md Part 1.
#include "proto.h"

#include <string.h>

#if defined(__AVR__)
#include <util/crc16.h>
#endif

namespace proto {

// ---------------------------------------------------------------- CRC-16/MCRF4XX

uint16_t crc16_update(uint16_t crc, uint8_t byte) {
#if defined(__AVR__)
    // avr-libc's CCITT update is the reflected 0x1021 (0x8408) step: with init 0xFFFF and no
    // final XOR it is exactly CRC-16/MCRF4XX, in a few hand-written instructions.
    return _crc_ccitt_update(crc, byte);
#else
    crc ^= byte;
    for (uint8_t bit = 0; bit < 8; ++bit) {
        crc = (crc & 1u) ? (uint16_t)((crc >> 1) ^ 0x8408u) : (uint16_t)(crc >> 1);
    }
    return crc;
#endif
}

uint16_t crc16(const uint8_t* data, uint8_t len) {
    uint16_t crc = CRC_INIT;
    for (uint8_t i = 0; i < len; ++i) crc = crc16_update(crc, data[i]);
    return crc;
}

// ---------------------------------------------------------------- little-endian helpers

static inline void put_u16(uint8_t* p, uint16_t v) {
    p[0] = (uint8_t)v;
    p[1] = (uint8_t)(v >> 8);
}
static inline void put_u32(uint8_t* p, uint32_t v) {
    p[0] = (uint8_t)v;
    p[1] = (uint8_t)(v >> 8);
    p[2] = (uint8_t)(v >> 16);
    p[3] = (uint8_t)(v >> 24);
}
static inline uint16_t get_u16(const uint8_t* p) { return (uint16_t)(p[0] | ((uint16_t)p[1] << 8)); }
static inline uint32_t get_u32(const uint8_t* p) {
    return (uint32_t)p[0] | ((uint32_t)p[1] << 8) | ((uint32_t)p[2] << 16) | ((uint32_t)p[3] << 24);
}
static inline void put_i16(uint8_t* p, int16_t v) { put_u16(p, (uint16_t)v); }
static inline int16_t get_i16(const uint8_t* p) { return (int16_t)get_u16(p); }

// ---------------------------------------------------------------- frames

int8_t payload_size(uint8_t type, Direction dir) {
    if (dir == HOST_TO_BOARD) {
        switch (type) {
            case HELLO: return HELLO_SIZE;
            case MOTOR: return MOTOR_SIZE;
            case CONFIG: return CONFIG_SIZE;
            case ESTOP: return ESTOP_SIZE;
            case CLEAR: return CLEAR_SIZE;
            case PING: return PING_SIZE;
            default: return -1;
        }
    }
    switch (type) {
        case IDENTIFY: return IDENTIFY_SIZE;
        case TELEMETRY: return TELEMETRY_SIZE;
        case ACK: return ACK_SIZE;
        case NACK: return NACK_SIZE;
        case FAULT: return FAULT_SIZE;
        case PONG: return PONG_SIZE;
        default: return -1;
    }
}

uint8_t encode_frame(uint8_t* out, uint8_t seq, uint8_t type, const uint8_t* payload, uint8_t n) {
    const uint8_t len = (uint8_t)(n + FRAME_OVERHEAD);
    out[0] = len;
    out[1] = seq;
    out[2] = type;
    if (n) memcpy(out + 3, payload, n);
    put_u16(out + 3 + n, crc16(out, (uint8_t)(3 + n)));
    out[len - 1] = SYNC;
    return len;
}

// ---------------------------------------------------------------- messages

// Offsets of the fields after a "xC" field (R-CHANNELS: they shift with the channel count).
const uint8_t CFG_SOFT_MAX = 9 + 2 * CHANNELS;
const uint8_t CFG_INVERT = 9 + 4 * CHANNELS;
const uint8_t TEL_DUTY = 4 + 2 * CHANNELS;
const uint8_t TEL_FLAGS = 4 + 4 * CHANNELS;

// A channel mask: one byte up to 8 channels, else a little-endian u16.
static inline void put_mask(uint8_t* p, ChannelMask v) {
    if (MASK_SIZE == 1) {
        p[0] = (uint8_t)v;
    } else {
        put_u16(p, (uint16_t)v);
    }
}
static inline ChannelMask get_mask(const uint8_t* p) {
    return MASK_SIZE == 1 ? (ChannelMask)p[0] : (ChannelMask)get_u16(p);
}

uint8_t pack_hello(const Hello& m, uint8_t* p) {
    p[0] = m.protocol_version;
    return HELLO_SIZE;
}
void unpack_hello(const uint8_t* p, Hello& m) { m.protocol_version = p[0]; }

uint8_t pack_motor(const Motor& m, uint8_t* p) {
    for (uint8_t i = 0; i < CHANNELS; ++i) put_i16(p + 2 * i, m.duty[i]);
    return MOTOR_SIZE;
}
void unpack_motor(const uint8_t* p, Motor& m) {
    for (uint8_t i = 0; i < CHANNELS; ++i) m.duty[i] = get_i16(p + 2 * i);
}

uint8_t pack_config(const Config& m, uint8_t* p) {
    put_u16(p + 0, m.sample_rate_hz);
    p[2] = m.oversample;
    put_u16(p + 3, m.watchdog_ms);
    put_u16(p + 5, m.rail_low);
    put_u16(p + 7, m.rail_high);
    for (uint8_t i = 0; i < CHANNELS; ++i) {
        put_u16(p + 9 + 2 * i, m.soft_min[i]);
        put_u16(p + CFG_SOFT_MAX + 2 * i, m.soft_max[i]);
    }
    put_mask(p + CFG_INVERT, m.invert_mask);
    return CONFIG_SIZE;
}
void unpack_config(const uint8_t* p, Config& m) {
    m.sample_rate_hz = get_u16(p + 0);
    m.oversample = p[2];
    m.watchdog_ms = get_u16(p + 3);
    m.rail_low = get_u16(p + 5);
    m.rail_high = get_u16(p + 7);
    for (uint8_t i = 0; i < CHANNELS; ++i) {
        m.soft_min[i] = get_u16(p + 9 + 2 * i);
        m.soft_max[i] = get_u16(p + CFG_SOFT_MAX + 2 * i);
    }
    m.invert_mask = get_mask(p + CFG_INVERT);
}

uint8_t pack_ping(const Ping& m, uint8_t* p) {
    put_u32(p, m.token);
    return PING_SIZE;
}
void unpack_ping(const uint8_t* p, Ping& m) { m.token = get_u32(p); }

uint8_t pack_identify(const Identify& m, uint8_t* p) {
    p[0] = m.protocol_version;
    put_u32(p + 1, m.build_id);
    p[5] = m.channel_count;
    put_u16(p + 6, m.adc_max);
    put_u16(p + 8, m.sample_rate_hz);
    p[10] = m.oversample;
    put_u16(p + 11, m.watchdog_ms);
    p[13] = m.reset_cause;
    return IDENTIFY_SIZE;
}
void unpack_identify(const uint8_t* p, Identify& m) {
    m.protocol_version = p[0];
    m.build_id = get_u32(p + 1);
    m.channel_count = p[5];
    m.adc_max = get_u16(p + 6);
    m.sample_rate_hz = get_u16(p + 8);
    m.oversample = p[10];
    m.watchdog_ms = get_u16(p + 11);
    m.reset_cause = p[13];
}

uint8_t pack_telemetry(const Telemetry& m, uint8_t* p) {
    put_u32(p, m.board_time_us);
    for (uint8_t i = 0; i < CHANNELS; ++i) {
        put_u16(p + 4 + 2 * i, m.raw[i]);
        put_i16(p + TEL_DUTY + 2 * i, m.duty[i]);
    }
    p[TEL_FLAGS] = m.state_flags;
    put_mask(p + TEL_FLAGS + 1, m.rail_mask);
    put_mask(p + TEL_FLAGS + 1 + MASK_SIZE, m.limit_mask);
    p[TEL_FLAGS + 1 + 2 * MASK_SIZE] = m.last_motor_seq;
    return TELEMETRY_SIZE;
}
void unpack_telemetry(const uint8_t* p, Telemetry& m) {
    m.board_time_us = get_u32(p);
    for (uint8_t i = 0; i < CHANNELS; ++i) {
        m.raw[i] = get_u16(p + 4 + 2 * i);
        m.duty[i] = get_i16(p + TEL_DUTY + 2 * i);
    }
    m.state_flags = p[TEL_FLAGS];
    m.rail_mask = get_mask(p + TEL_FLAGS + 1);
    m.limit_mask = get_mask(p + TEL_FLAGS + 1 + MASK_SIZE);
    m.last_motor_seq = p[TEL_FLAGS + 1 + 2 * MASK_SIZE];
}

uint8_t pack_ack(const Ack& m, uint8_t* p) {
    p[0] = m.acked_seq;
    p[1] = m.acked_type;
    return ACK_SIZE;
}
void unpack_ack(const uint8_t* p, Ack& m) {
    m.acked_seq = p[0];
    m.acked_type = p[1];
}

uint8_t pack_nack(const Nack& m, uint8_t* p) {
    p[0] = m.acked_seq;
    p[1] = m.acked_type;
    p[2] = m.code;
    return NACK_SIZE;
}
void unpack_nack(const uint8_t* p, Nack& m) {
    m.acked_seq = p[0];
    m.acked_type = p[1];
    m.code = p[2];
}

uint8_t pack_fault(const Fault& m, uint8_t* p) {
    p[0] = m.code;
    p[1] = m.channel;
    put_u16(p + 2, m.detail);
    put_u32(p + 4, m.board_time_us);
    return FAULT_SIZE;
}
void unpack_fault(const uint8_t* p, Fault& m) {
    m.code = p[0];
    m.channel = p[1];
    m.detail = get_u16(p + 2);
    m.board_time_us = get_u32(p + 4);
}

uint8_t pack_pong(const Pong& m, uint8_t* p) {
    put_u32(p, m.token);
    put_u32(p + 4, m.board_time_us);
    return PONG_SIZE;
}
void unpack_pong(const uint8_t* p, Pong& m) {
    m.token = get_u32(p);
    m.board_time_us = get_u32(p + 4);
}

void config_defaults(Config& c) {
    c.sample_rate_hz = 200;
    c.oversample = 4;
    c.watchdog_ms = 100;
    c.rail_low = 64;
    c.rail_high = 16304;
    for (uint8_t i = 0; i < CHANNELS; ++i) {
        c.soft_min[i] = 0;
        c.soft_max[i] = ADC_MAX;
    }
    c.invert_mask = 0;
}

bool config_valid(const Config& c) {
    if (c.sample_rate_hz < 10 || c.sample_rate_hz > 500) return false;
    if (c.oversample < 1 || c.oversample > 16) return false;
    if (c.watchdog_ms < 20 || c.watchdog_ms > 2000) return false;
    for (uint8_t i = 0; i < CHANNELS; ++i) {
        // The window must be wider than the soft-limit hysteresis (protocol.md §1.4): with
        // soft_max - soft_min <= 32 a reading can hold both limits at once and lock the channel.
        if (!(c.soft_min[i] < c.soft_max[i])) return false;
        if ((uint16_t)(c.soft_max[i] - c.soft_min[i]) <= SOFT_LIMIT_HYSTERESIS) return false;
    }
    return true;
}

bool motor_valid(const Motor& m) {
    for (uint8_t i = 0; i < CHANNELS; ++i) {
        if (m.duty[i] > DUTY_MAX || m.duty[i] < -DUTY_MAX) return false;
    }
    return true;
}

// ---------------------------------------------------------------- receiver

Decoder::Decoder(Direction dir) : dir_(dir) { reset(); }

void Decoder::reset() {
    start_ = 0;
    count_ = 0;
    consume_ = 0;
    in_run_ = false;
    memset(&counters_, 0, sizeof counters_);
}

void Decoder::settle() {
    if (consume_) {  // the frame handed out last time leaves the buffer now
        start_ = (uint8_t)(start_ + consume_);
        count_ = (uint8_t)(count_ - consume_);
        consume_ = 0;
    }
}

bool Decoder::push(uint8_t byte) {
    settle();
    if (count_ >= MAX_FRAME_LEN) return false;
    if ((uint16_t)start_ + count_ >= sizeof buf_) {
        memmove(buf_, buf_ + start_, count_);
        start_ = 0;
    }
    buf_[start_ + count_] = byte;
    ++count_;
    return true;
}

void Decoder::drop_one() {
    ++start_;
    --count_;
    ++counters_.bytes_skipped;
    if (!in_run_) {
        ++counters_.resyncs;
        in_run_ = true;
    }
}

void Decoder::drop_head() {
    settle();
    if (count_) drop_one();
}

Decoder::Event Decoder::poll(FrameView& out) {
    settle();
    while (count_) {
        const uint8_t* f = buf_ + start_;
        const uint8_t len = f[0];
        if (len < MIN_FRAME_LEN || len > MAX_FRAME_LEN) {  // 1. a valid LEN
            drop_one();
            continue;
        }
        if (count_ < len) return NONE;  // 2. wait for LEN bytes
        if (f[len - 1] != SYNC) {       // 3. SYNC
            drop_one();
            continue;
        }
        if (crc16(f, (uint8_t)(len - 3)) != get_u16(f + len - 3)) {  // 4. CRC
            ++counters_.crc_errors;
            drop_one();
            continue;
        }
        const int8_t size = payload_size(f[2], dir_);
        if (size < 0 || len != size + FRAME_OVERHEAD) {  // 5. TYPE and payload size
            ++counters_.malformed;
            out.seq = f[1];
            out.type = f[2];
            out.len = len;
            out.payload = f + 3;  // still in buf_: a drop only moves start_
            drop_one();
            if (size < 0) return UNKNOWN_TYPE;
            continue;
        }
        ++counters_.frames;  // 6. accept
        in_run_ = false;
        out.seq = f[1];
        out.type = f[2];
        out.len = len;
        out.payload = f + 3;
        consume_ = len;
        return FRAME;
    }
    return NONE;
}

}  // namespace proto
