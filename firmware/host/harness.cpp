// Host test harness for the firmware's codec (proto.cpp) and board logic (board.cpp).
//
// The exact same sources as the sketch, with hal.h implemented by fakes: a fake clock, fake
// SoftPot conversions, a captured TX stream and an injectable RX stream. Python drives it
// over stdin/stdout, one command per line; every reply is JSON lines followed by a line
// "ok" (or "err <reason>"). Commands:
//
//   crc <hex>                          {"crc": n}
//   encode <TYPE> <seq> <v>...         {"hex": ...}; values in protocol.md field order,
//                                      x6 fields flattened (channel 0 first)
//   decode <direction> [<hex>]         one {"seq","type","fields"} per accepted frame,
//                                      {"unknown_type": {...}} per good-CRC unknown TYPE,
//                                      then {"counters": {...}, "pending": n}
//   boot <reset_cause> <build_id> <t0_us>   fresh Board at clock t0, Board::begin()
//   rx <hex>                           queue bytes for the board, then one poll
//   rxq <hex>                          queue bytes without a poll (a main-loop stall)
//   advance <us> [<step_us>]           move the clock, polling every step (default 100)
//   adc <v0..v5> / adc2 <v0..v5>       10-bit conversion values (adc2: odd rounds)
//   adctime <us>                       conversion time per conversion (default 120: 15 ADC clocks)
//   txroom <n>                         free TX space the fake reports (default 255)
//   overflow                           make hal_rx_take_overflow() report a loss
//   state                              {"state": ..., "applied": [...], ...}
//
// A model of the Uno's three PWM timers (fast PWM, /64: one tick = 4 us, 256 ticks a period;
// OCRx double-buffered and loaded at BOTTOM; the compare output latch set at BOTTOM, cleared
// one tick after the compare match, and frozen while disconnected; the pin is the latch when
// connected, the PORT bit (0) when not, and floats (read low: the pull-down) as an input)
// runs under the PWM sequencer (pwm_seq.cpp), without the board:
//   pwminit <phase0> <phase1> <phase2> [naive|delay <ticks>]   reset the timers (TCNT0..2 at
//                                      t = 0) and the sequencer; `naive`: the pre-fix sequence
//                                      instead; `delay`: the timers run on this many ticks
//                                      after every pin read (the chip's instructions between
//                                      reading PINx and writing TCCRxA)
//   pwmset <ch> <duty>                 request a duty now
//   pwmrun <us> [<service_us>]         run the model tick by tick, calling the sequencer's
//                                      service every service_us (default 20); prints
//                                      {"t": us, "ch": c, "pin": 0|1|2 (floating), "dir": 0|1}
//                                      at every change of a pin or DIR
//
// While the board runs, the fakes print events as they happen:
//   {"t": us, "out": ch, "duty": d}                          every hal_set_output()
//   {"t": us, "adc_start": k}                                every hal_adc_start()
//   {"t": us, "tx": {"seq","type","fields"}, "hex": ...}     every frame the board sends
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include <deque>
#include <iostream>
#include <new>
#include <sstream>
#include <string>
#include <vector>

#include "board.h"
#include "hal.h"
#include "proto.h"
#include "pwm_seq.h"

using namespace proto;

// ---------------------------------------------------------------- output helpers

static std::string hex_of(const uint8_t* data, size_t n) {
    static const char digits[] = "0123456789abcdef";
    std::string s;
    for (size_t i = 0; i < n; ++i) {
        s += digits[data[i] >> 4];
        s += digits[data[i] & 15];
    }
    return s;
}

static bool parse_hex(const std::string& s, std::vector<uint8_t>& out) {
    if (s.size() % 2) return false;
    out.clear();
    for (size_t i = 0; i < s.size(); i += 2) {
        char pair[3] = {s[i], s[i + 1], 0};
        char* end = 0;
        long v = strtol(pair, &end, 16);
        if (*end) return false;
        out.push_back((uint8_t)v);
    }
    return true;
}

struct Json {
    std::ostringstream o;
    bool first;
    Json() : first(true) { o << "{"; }
    void key(const char* k) {
        if (!first) o << ",";
        first = false;
        o << "\"" << k << "\":";
    }
    void num(const char* k, long long v) {
        key(k);
        o << v;
    }
    template <class T>
    void arr(const char* k, const T* v) {
        key(k);
        o << "[";
        for (int i = 0; i < CHANNELS; ++i) o << (i ? "," : "") << (long long)v[i];
        o << "]";
    }
    void raw(const char* k, const std::string& json) {
        key(k);
        o << json;
    }
    void str(const char* k, const char* v) {
        key(k);
        o << "\"" << v << "\"";
    }
    std::string done() { return o.str() + "}"; }
};

static const char* type_name(uint8_t t) {
    switch (t) {
        case HELLO: return "HELLO";
        case MOTOR: return "MOTOR";
        case CONFIG: return "CONFIG";
        case ESTOP: return "ESTOP";
        case CLEAR: return "CLEAR";
        case PING: return "PING";
        case IDENTIFY: return "IDENTIFY";
        case TELEMETRY: return "TELEMETRY";
        case ACK: return "ACK";
        case NACK: return "NACK";
        case FAULT: return "FAULT";
        case PONG: return "PONG";
        default: return 0;
    }
}

static int type_of(const std::string& name) {
    static const uint8_t all[] = {HELLO, MOTOR, CONFIG, ESTOP, CLEAR, PING,
                                  IDENTIFY, TELEMETRY, ACK, NACK, FAULT, PONG};
    for (size_t i = 0; i < sizeof all; ++i) {
        if (name == type_name(all[i])) return all[i];
    }
    return -1;
}

// The payload's fields as a JSON object, named as in protocol.md.
static std::string fields_json(uint8_t type, const uint8_t* p) {
    Json j;
    switch (type) {
        case HELLO: {
            Hello m;
            unpack_hello(p, m);
            j.num("protocol_version", m.protocol_version);
            break;
        }
        case MOTOR: {
            Motor m;
            unpack_motor(p, m);
            j.arr("duty", m.duty);
            break;
        }
        case CONFIG: {
            Config m;
            unpack_config(p, m);
            j.num("sample_rate_hz", m.sample_rate_hz);
            j.num("oversample", m.oversample);
            j.num("watchdog_ms", m.watchdog_ms);
            j.num("rail_low", m.rail_low);
            j.num("rail_high", m.rail_high);
            j.arr("soft_min", m.soft_min);
            j.arr("soft_max", m.soft_max);
            j.num("invert_mask", m.invert_mask);
            break;
        }
        case ESTOP:
        case CLEAR:
            break;
        case PING: {
            Ping m;
            unpack_ping(p, m);
            j.num("token", m.token);
            break;
        }
        case IDENTIFY: {
            Identify m;
            unpack_identify(p, m);
            j.num("protocol_version", m.protocol_version);
            j.num("build_id", m.build_id);
            j.num("channel_count", m.channel_count);
            j.num("adc_max", m.adc_max);
            j.num("sample_rate_hz", m.sample_rate_hz);
            j.num("oversample", m.oversample);
            j.num("watchdog_ms", m.watchdog_ms);
            j.num("reset_cause", m.reset_cause);
            break;
        }
        case TELEMETRY: {
            Telemetry m;
            unpack_telemetry(p, m);
            j.num("board_time_us", m.board_time_us);
            j.arr("raw", m.raw);
            j.arr("duty", m.duty);
            j.num("state_flags", m.state_flags);
            j.num("rail_mask", m.rail_mask);
            j.num("limit_mask", m.limit_mask);
            j.num("last_motor_seq", m.last_motor_seq);
            break;
        }
        case ACK: {
            Ack m;
            unpack_ack(p, m);
            j.num("acked_seq", m.acked_seq);
            j.num("acked_type", m.acked_type);
            break;
        }
        case NACK: {
            Nack m;
            unpack_nack(p, m);
            j.num("acked_seq", m.acked_seq);
            j.num("acked_type", m.acked_type);
            j.num("code", m.code);
            break;
        }
        case FAULT: {
            Fault m;
            unpack_fault(p, m);
            j.num("code", m.code);
            j.num("channel", m.channel);
            j.num("detail", m.detail);
            j.num("board_time_us", m.board_time_us);
            break;
        }
        case PONG: {
            Pong m;
            unpack_pong(p, m);
            j.num("token", m.token);
            j.num("board_time_us", m.board_time_us);
            break;
        }
        default:
            break;
    }
    return j.done();
}

static std::string frame_json(const FrameView& f) {
    Json j;
    j.num("seq", f.seq);
    j.str("type", type_name(f.type));
    j.raw("fields", fields_json(f.type, f.payload));
    return j.done();
}

// ---------------------------------------------------------------- encode

// Reads the values for `type` from `in` (protocol.md order, x6 flattened) into a payload.
static bool read_payload(uint8_t type, std::istringstream& in, uint8_t* p, uint8_t& n) {
    long long v[40];
    int count = 0;
    while (count < 40 && (in >> v[count])) ++count;
    int need = -1;
    switch (type) {
        case HELLO: {
            need = 1;
            if (count != need) return false;
            Hello m;
            m.protocol_version = (uint8_t)v[0];
            n = pack_hello(m, p);
            break;
        }
        case MOTOR: {
            need = 6;
            if (count != need) return false;
            Motor m;
            for (int i = 0; i < 6; ++i) m.duty[i] = (int16_t)v[i];
            n = pack_motor(m, p);
            break;
        }
        case CONFIG: {
            need = 18;
            if (count != need) return false;
            Config m;
            m.sample_rate_hz = (uint16_t)v[0];
            m.oversample = (uint8_t)v[1];
            m.watchdog_ms = (uint16_t)v[2];
            m.rail_low = (uint16_t)v[3];
            m.rail_high = (uint16_t)v[4];
            for (int i = 0; i < 6; ++i) m.soft_min[i] = (uint16_t)v[5 + i];
            for (int i = 0; i < 6; ++i) m.soft_max[i] = (uint16_t)v[11 + i];
            m.invert_mask = (uint8_t)v[17];
            n = pack_config(m, p);
            break;
        }
        case ESTOP:
        case CLEAR:
            if (count != 0) return false;
            n = 0;
            break;
        case PING: {
            if (count != 1) return false;
            Ping m;
            m.token = (uint32_t)v[0];
            n = pack_ping(m, p);
            break;
        }
        case IDENTIFY: {
            if (count != 8) return false;
            Identify m;
            m.protocol_version = (uint8_t)v[0];
            m.build_id = (uint32_t)v[1];
            m.channel_count = (uint8_t)v[2];
            m.adc_max = (uint16_t)v[3];
            m.sample_rate_hz = (uint16_t)v[4];
            m.oversample = (uint8_t)v[5];
            m.watchdog_ms = (uint16_t)v[6];
            m.reset_cause = (uint8_t)v[7];
            n = pack_identify(m, p);
            break;
        }
        case TELEMETRY: {
            if (count != 17) return false;
            Telemetry m;
            m.board_time_us = (uint32_t)v[0];
            for (int i = 0; i < 6; ++i) m.raw[i] = (uint16_t)v[1 + i];
            for (int i = 0; i < 6; ++i) m.duty[i] = (int16_t)v[7 + i];
            m.state_flags = (uint8_t)v[13];
            m.rail_mask = (uint8_t)v[14];
            m.limit_mask = (uint8_t)v[15];
            m.last_motor_seq = (uint8_t)v[16];
            n = pack_telemetry(m, p);
            break;
        }
        case ACK: {
            if (count != 2) return false;
            Ack m;
            m.acked_seq = (uint8_t)v[0];
            m.acked_type = (uint8_t)v[1];
            n = pack_ack(m, p);
            break;
        }
        case NACK: {
            if (count != 3) return false;
            Nack m;
            m.acked_seq = (uint8_t)v[0];
            m.acked_type = (uint8_t)v[1];
            m.code = (uint8_t)v[2];
            n = pack_nack(m, p);
            break;
        }
        case FAULT: {
            if (count != 4) return false;
            Fault m;
            m.code = (uint8_t)v[0];
            m.channel = (uint8_t)v[1];
            m.detail = (uint16_t)v[2];
            m.board_time_us = (uint32_t)v[3];
            n = pack_fault(m, p);
            break;
        }
        case PONG: {
            if (count != 2) return false;
            Pong m;
            m.token = (uint32_t)v[0];
            m.board_time_us = (uint32_t)v[1];
            n = pack_pong(m, p);
            break;
        }
        default:
            return false;
    }
    return true;
}

// ---------------------------------------------------------------- fake hardware

static uint32_t g_now_us = 0;
static int16_t g_output[CHANNELS];
static std::deque<uint8_t> g_rx;
static bool g_rx_lost = false;
static unsigned g_tx_room = 255;
static Decoder g_tx_decoder(BOARD_TO_HOST);  // checks every byte the board sends

static uint16_t g_adc_value[CHANNELS];
static uint16_t g_adc_value_odd[CHANNELS];
static uint32_t g_adc_conv_us = 120;
static bool g_adc_busy = false;
static uint8_t g_adc_k = 0;
static uint32_t g_adc_start_us = 0;

void hal_set_output(uint8_t ch, int16_t duty_permille) {
    if (ch >= CHANNELS) abort();
    g_output[ch] = duty_permille;
    printf("{\"t\":%u,\"out\":%u,\"duty\":%d}\n", g_now_us, ch, duty_permille);
}

static bool g_adc_fast = false;
static bool g_adc_conv_set = false;  // `adctime` given: use it whatever the ADC clock

void hal_output_service(uint32_t now_us) { (void)now_us; }

// The fake pins switch at once (the sequencer's timing is test_firmware_pwm's): a channel
// drives whenever its duty gives a non-zero compare value.
bool hal_output_driving(uint8_t ch) { return pwm::compare_value(g_output[ch]) != 0; }

uint32_t hal_clock_us() { return g_now_us; }

void hal_adc_arm(uint32_t start_us, uint8_t oversample, bool fast) {
    if (g_adc_busy) abort();  // the board must never re-arm a running acquisition
    if ((int32_t)(start_us - g_now_us) < 0) abort();  // nor arm one to start in the past
    g_adc_busy = true;
    g_adc_k = oversample;
    g_adc_fast = fast;
    g_adc_start_us = start_us;  // the chip's interrupt starts it then, whatever the loop does
    printf("{\"t\":%u,\"adc_start\":%u,\"fast\":%d}\n", start_us, oversample, fast ? 1 : 0);
}

bool hal_adc_disarm() {
    if (!g_adc_busy || (int32_t)(g_now_us - g_adc_start_us) >= 0) return false;
    g_adc_busy = false;
    return true;
}

bool hal_adc_done() {
    if (!g_adc_busy) return false;
    // one thrown-away conversion per channel, then k: 6 x (k + 1) conversions
    // 15 ADC clocks a conversion (board.cpp's model of the chip)
    const uint32_t conv_us = g_adc_conv_set ? g_adc_conv_us : (g_adc_fast ? 60 : 120);
    return (int32_t)(g_now_us - g_adc_start_us) >= (int32_t)(conv_us * CHANNELS * (g_adc_k + 1u));
}

bool hal_adc_poll(uint16_t sums[6]) {
    if (!hal_adc_done()) return false;
    for (int ch = 0; ch < CHANNELS; ++ch) {
        uint32_t sum = 0;
        for (int round = 0; round < g_adc_k; ++round) {
            sum += (round & 1) ? g_adc_value_odd[ch] : g_adc_value[ch];
        }
        sums[ch] = (uint16_t)sum;
    }
    g_adc_busy = false;
    return true;
}

void hal_estop_cut_release() {}

bool hal_rx_read(uint8_t* byte, bool* estop_cut) {
    *estop_cut = false;  // the harness has no receive interrupt: the board's decoder decides
    if (g_rx.empty()) return false;
    *byte = g_rx.front();
    g_rx.pop_front();
    return true;
}

bool hal_rx_take_overflow() {
    bool lost = g_rx_lost;
    g_rx_lost = false;
    return lost;
}

uint8_t hal_tx_room() { return (uint8_t)(g_tx_room > 255 ? 255 : g_tx_room); }

void hal_tx_write(const uint8_t* data, uint8_t len) {
    int frames = 0;
    for (uint8_t i = 0; i < len; ++i) {
        g_tx_decoder.push(data[i]);
        FrameView f;
        Decoder::Event ev;
        while ((ev = g_tx_decoder.poll(f)) != Decoder::NONE) {
            if (ev != Decoder::FRAME) abort();
            printf("{\"t\":%u,\"tx\":%s,\"hex\":\"%s\"}\n", g_now_us, frame_json(f).c_str(),
                   hex_of(data, len).c_str());
            ++frames;
        }
    }
    // Every write is exactly one well-formed frame.
    if (frames != 1 || g_tx_decoder.pending() != 0) abort();
}

// ---------------------------------------------------------------- PWM timer model

namespace model {
const uint32_t TICK_US = 4;
struct Chan {
    uint8_t ocr_buf, ocr_act;
    bool latch, com, ddr, dir;
};
uint8_t tcnt[3];
Chan ch[6];
uint32_t now_us;
bool naive;
bool irq_blocked;
int read_delay_ticks;
const uint8_t TIMER_OF[6] = {2, 0, 0, 1, 1, 2};

void tick();

void init(const uint8_t phase[3], bool use_naive, int delay_ticks) {
    read_delay_ticks = delay_ticks;
    for (int t = 0; t < 3; ++t) tcnt[t] = phase[t];
    for (int c = 0; c < 6; ++c) {
        ch[c] = Chan();
        ch[c].ddr = true;
    }
    now_us = 0;
    naive = use_naive;
    irq_blocked = false;
    pwm::reset();
}

int pin(int c) {
    const Chan& k = ch[c];
    if (!k.ddr) return 2;
    return k.com ? (k.latch ? 1 : 0) : 0;
}

void tick() {
    for (int t = 0; t < 3; ++t) tcnt[t] = (uint8_t)(tcnt[t] + 1);
    for (int c = 0; c < 6; ++c) {
        Chan& k = ch[c];
        const uint8_t n = tcnt[TIMER_OF[c]];
        if (n == 0) {
            k.ocr_act = k.ocr_buf;
            if (k.com) k.latch = true;
        } else if (k.com && n == (uint8_t)(k.ocr_act + 1) && k.ocr_act != 255) {
            k.latch = false;
        }
    }
    now_us += TICK_US;
}
}  // namespace model

void pwm_hw_lock() { model::irq_blocked = true; }
void pwm_hw_unlock() { model::irq_blocked = false; }
bool pwm_hw_pin_high(uint8_t c) {
    const bool high = model::pin(c) == 1;
    for (int i = 0; i < model::read_delay_ticks; ++i) model::tick();
    return high;
}
void pwm_hw_connect(uint8_t c, bool on) { model::ch[c].com = on; }
void pwm_hw_pin_output(uint8_t c, bool output) { model::ch[c].ddr = output; }
void pwm_hw_write_ocr(uint8_t c, uint8_t v) { model::ch[c].ocr_buf = v; }
uint8_t pwm_hw_counter(uint8_t c) { return model::tcnt[model::TIMER_OF[c]]; }
void pwm_hw_write_dir(uint8_t c, bool positive) { model::ch[c].dir = positive; }

// The sequence before the fix: disconnect, DIR, OCRx, reconnect, all at once.
static void naive_set(uint8_t c, int16_t duty) {
    const uint8_t v = pwm::compare_value(duty);
    pwm_hw_connect(c, false);
    if (v == 0) return;
    pwm_hw_write_dir(c, duty > 0);
    pwm_hw_write_ocr(c, v);
    pwm_hw_connect(c, true);
}

static void trace_changes(int last_pin[6], int last_dir[6]) {
    for (int c = 0; c < 6; ++c) {
        const int p = model::pin(c);
        const int d = model::ch[c].dir ? 1 : 0;
        if (p != last_pin[c] || d != last_dir[c]) {
            printf("{\"t\":%u,\"ch\":%d,\"pin\":%d,\"dir\":%d}\n", model::now_us, c, p, d);
            last_pin[c] = p;
            last_dir[c] = d;
        }
    }
}

// ---------------------------------------------------------------- commands

static Board* g_board = 0;
alignas(Board) static unsigned char g_board_store[sizeof(Board)];

static const char* state_name(Board::State s) {
    switch (s) {
        case Board::BOOT: return "BOOT";
        case Board::WAIT_HELLO: return "WAIT_HELLO";
        case Board::ARMED: return "ARMED";
    }
    return "?";
}

static std::string counters_json(const Counters& c) {
    Json j;
    j.num("frames", c.frames);
    j.num("crc_errors", c.crc_errors);
    j.num("malformed", c.malformed);
    j.num("bytes_skipped", c.bytes_skipped);
    j.num("resyncs", c.resyncs);
    return j.done();
}

static bool need_board(std::string& err) {
    if (g_board) return true;
    err = "no board: boot first";
    return false;
}

static bool run(const std::string& line, std::string& err) {
    std::istringstream in(line);
    std::string cmd;
    in >> cmd;
    if (cmd.empty()) return true;
    if (cmd == "crc") {
        std::string hex;
        in >> hex;
        std::vector<uint8_t> data;
        if (!parse_hex(hex, data) || data.size() > 255) return err = "bad hex", false;
        printf("{\"crc\":%u}\n", crc16(data.data(), (uint8_t)data.size()));
        return true;
    }
    if (cmd == "encode") {
        std::string name;
        long seq = -1;
        in >> name >> seq;
        int type = type_of(name);
        if (type < 0) return err = "unknown type " + name, false;
        if (seq < 0 || seq > 255) return err = "bad seq", false;
        uint8_t payload[MAX_PAYLOAD];
        uint8_t n = 0;
        if (!read_payload((uint8_t)type, in, payload, n)) return err = "bad field values", false;
        uint8_t frame[MAX_FRAME_LEN];
        uint8_t len = encode_frame(frame, (uint8_t)seq, (uint8_t)type, payload, n);
        printf("{\"hex\":\"%s\"}\n", hex_of(frame, len).c_str());
        return true;
    }
    if (cmd == "decode") {
        std::string dir, hex;
        in >> dir >> hex;
        Direction d;
        if (dir == "host_to_board") {
            d = HOST_TO_BOARD;
        } else if (dir == "board_to_host") {
            d = BOARD_TO_HOST;
        } else {
            return err = "bad direction", false;
        }
        std::vector<uint8_t> data;
        if (!parse_hex(hex, data)) return err = "bad hex", false;
        Decoder dec(d);
        for (size_t i = 0; i < data.size(); ++i) {
            if (!dec.push(data[i])) return err = "decoder buffer overrun", false;
            FrameView f;
            Decoder::Event ev;
            while ((ev = dec.poll(f)) != Decoder::NONE) {
                if (ev == Decoder::FRAME) {
                    printf("%s\n", frame_json(f).c_str());
                } else {
                    Json j;
                    j.num("seq", f.seq);
                    j.num("type", f.type);
                    j.num("len", f.len);
                    printf("{\"unknown_type\":%s}\n", j.done().c_str());
                }
            }
        }
        printf("{\"counters\":%s,\"pending\":%u}\n", counters_json(dec.counters()).c_str(),
               dec.pending());
        return true;
    }
    if (cmd == "boot") {
        long long cause = 0, build = 0, t0 = 0;
        if (!(in >> cause >> build >> t0)) return err = "usage: boot <cause> <build_id> <t0>", false;
        if (g_board) g_board->~Board();
        g_board = new (g_board_store) Board();
        g_now_us = (uint32_t)t0;
        g_rx.clear();
        g_rx_lost = false;
        g_adc_busy = false;
        g_tx_decoder.reset();
        g_board->begin(g_now_us, (uint8_t)cause, (uint32_t)build);
        return true;
    }
    if (cmd == "rx" || cmd == "rxq") {
        if (!need_board(err)) return false;
        std::string hex;
        in >> hex;
        std::vector<uint8_t> data;
        if (!parse_hex(hex, data)) return err = "bad hex", false;
        g_rx.insert(g_rx.end(), data.begin(), data.end());
        if (cmd == "rx") g_board->poll(g_now_us);
        return true;
    }
    if (cmd == "advance") {
        if (!need_board(err)) return false;
        long long us = 0, step = 100;
        in >> us;
        if (!(in >> step)) step = 100;
        if (us < 0 || step <= 0) return err = "bad advance", false;
        for (long long done = 0; done < us;) {
            long long dt = us - done < step ? us - done : step;
            g_now_us += (uint32_t)dt;
            done += dt;
            g_board->poll(g_now_us);
        }
        return true;
    }
    if (cmd == "adc" || cmd == "adc2") {
        uint16_t* target = cmd == "adc" ? g_adc_value : g_adc_value_odd;
        long v[6];
        for (int i = 0; i < 6; ++i) {
            if (!(in >> v[i]) || v[i] < 0 || v[i] > 1023) return err = "adc: six values 0..1023", false;
        }
        for (int i = 0; i < 6; ++i) {
            target[i] = (uint16_t)v[i];
            if (cmd == "adc") g_adc_value_odd[i] = (uint16_t)v[i];
        }
        return true;
    }
    if (cmd == "adctime") {
        long v = 0;
        if (!(in >> v) || v < 0) return err = "bad adctime", false;
        g_adc_conv_us = (uint32_t)v;
        g_adc_conv_set = true;
        return true;
    }
    if (cmd == "txroom") {
        long v = 0;
        if (!(in >> v) || v < 0) return err = "bad txroom", false;
        g_tx_room = (unsigned)v;
        return true;
    }
    if (cmd == "overflow") {
        g_rx_lost = true;
        return true;
    }
    if (cmd == "pwminit") {
        long ph[3];
        for (int t = 0; t < 3; ++t) {
            if (!(in >> ph[t]) || ph[t] < 0 || ph[t] > 255) return err = "pwminit: 3 phases 0..255", false;
        }
        std::string mode;
        in >> mode;
        int delay = 0;
        if (mode == "delay" && !(in >> delay)) return err = "pwminit: delay <ticks>", false;
        const uint8_t phase[3] = {(uint8_t)ph[0], (uint8_t)ph[1], (uint8_t)ph[2]};
        model::init(phase, mode == "naive", delay);
        return true;
    }
    if (cmd == "pwmset") {
        long c = -1, duty = 0;
        if (!(in >> c >> duty) || c < 0 || c > 5 || duty < -1000 || duty > 1000) {
            return err = "pwmset <ch 0..5> <duty>", false;
        }
        int last_pin[6], last_dir[6];
        for (int k = 0; k < 6; ++k) last_pin[k] = model::pin(k), last_dir[k] = model::ch[k].dir;
        if (model::naive) {
            naive_set((uint8_t)c, (int16_t)duty);
        } else {
            pwm::set((uint8_t)c, (int16_t)duty, model::now_us);
        }
        trace_changes(last_pin, last_dir);
        return true;
    }
    if (cmd == "pwmrun") {
        long long us = 0, service = 20;
        in >> us;
        if (!(in >> service)) service = 20;
        if (us < 0 || service <= 0) return err = "bad pwmrun", false;
        int last_pin[6], last_dir[6];
        for (int k = 0; k < 6; ++k) last_pin[k] = model::pin(k), last_dir[k] = model::ch[k].dir;
        const uint32_t end = model::now_us + (uint32_t)us;
        uint32_t next_service = model::now_us;
        while ((int32_t)(end - model::now_us) > 0) {
            model::tick();
            trace_changes(last_pin, last_dir);
            if ((int32_t)(model::now_us - next_service) >= 0) {
                next_service += (uint32_t)service;
                if (!model::naive) pwm::service(model::now_us);
                trace_changes(last_pin, last_dir);
            }
        }
        return true;
    }
    if (cmd == "state") {
        if (!need_board(err)) return false;
        Json j;
        j.num("t", g_now_us);
        j.str("state", state_name(g_board->state()));
        j.arr("applied", g_board->applied());
        j.arr("outputs", g_output);
        j.num("state_flags", g_board->state_flags());
        j.raw("rx_counters", counters_json(g_board->rx_counters()));
        j.num("telemetry_dropped", g_board->telemetry_dropped());
        const Config& c = g_board->config();
        uint8_t p[CONFIG_SIZE];
        pack_config(c, p);
        j.raw("config", fields_json(CONFIG, p));
        printf("%s\n", j.done().c_str());
        return true;
    }
    err = "unknown command " + cmd;
    return false;
}

int main() {
    std::string line;
    while (std::getline(std::cin, line)) {
        while (!line.empty() && (line[line.size() - 1] == '\n' || line[line.size() - 1] == '\r')) {
            line.erase(line.size() - 1);
        }
        std::string err;
        if (run(line, err)) {
            printf("ok\n");
        } else {
            printf("err %s\n", err.c_str());
        }
        fflush(stdout);
    }
    if (g_board) g_board->~Board();
    return 0;
}
