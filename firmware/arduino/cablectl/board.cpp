// Board logic of cablectl: see board.h and protocol.md §1.3-§1.5.
#include "board.h"

#include <string.h>

#include "hal.h"

using namespace proto;

namespace {
const uint8_t MAX_RX_BYTES_PER_POLL = 64;  // keeps one pass short even under a byte flood

// One conversion as the acquisition runs them (single conversions, each started from the
// previous one's interrupt): 13 ADC clocks, plus the wait for the next ADC clock edge after
// ADSC is set and the interrupt's latency: 15 ADC clocks at most, 120 us at 125 kHz (60 us at
// 250 kHz). (The ADC stays enabled, so the 25-clock first conversion comes once, at boot.)
const uint32_t CONVERSION_US_SLOW = 120;
// The next acquisition is armed only for an instant at least this far ahead: nearer ones are
// skipped (a stall, a rate change), so an acquisition never starts late.
const int32_t ARM_LEAD_US = 20;
}

Board::Board() : decoder_(HOST_TO_BOARD) {
    config_defaults(cfg_);
    state_ = BOOT;
    tx_seq_ = 0;
    reset_cause_ = 0;
    build_id_ = 0;
    memset(commanded_, 0, sizeof commanded_);
    memset(applied_, 0, sizeof applied_);
    memset(raw_, 0, sizeof raw_);
    have_raw_ = false;
    estop_ = false;
    estop_cut_ = false;
    estop_frames_ = 0;
    estop_frames_at_cut_ = 0;
    estop_button_ = false;
    low_seen_mask_ = 0;
    suspect_mask_ = 0;
    watchdog_tripped_ = false;
    watchdog_armed_ = false;
    rail_mask_ = 0;
    limit_mask_ = 0;
    at_max_mask_ = 0;
    at_min_mask_ = 0;
    last_motor_seq_ = 0;
    last_motor_us_ = 0;
    sampling_ = false;
    adc_fast_ = false;
    acq_oversample_ = 1;
    sample_time_us_ = 0;
    next_sample_us_ = 0;
    next_sample_frac_ = 0;
    rx_overflow_since_telemetry_ = false;
    estop_nack_blocked_ = false;
    estop_nack_us_ = 0;
    overflow_fault_blocked_ = false;
    overflow_fault_us_ = 0;
    telemetry_dropped_ = 0;
    last_rx_us_ = 0;
}

void Board::begin(uint32_t now_us, uint8_t reset_cause, uint32_t build_id) {
    reset_cause_ = reset_cause;
    build_id_ = build_id;
    state_ = BOOT;
    zero_outputs_now();
    send_identify();
    state_ = WAIT_HELLO;
    if (reset_cause & RESET_WATCHDOG) {
        send_fault(FAULT_HW_RESET, FAULT_CHANNEL_BOARD, reset_cause, now_us);
    }
    choose_adc_clock();
    restart_sample_grid(now_us);  // sampling runs from boot on, in WAIT_HELLO too
    last_rx_us_ = now_us;
}

uint8_t Board::state_flags() const {
    uint8_t flags = 0;
    if (estop_) flags |= FLAG_ESTOP;
    if (watchdog_tripped_) flags |= FLAG_WATCHDOG;
    if (state_ == ARMED) flags |= FLAG_ARMED;
    if (rx_overflow_since_telemetry_) flags |= FLAG_RX_OVERFLOW;
    if (estop_button_) flags |= FLAG_ESTOP_BUTTON;
    return flags;
}

void Board::poll_timers(uint32_t now_us) {
    hal_output_service(now_us);
    if (estop_nack_blocked_ && now_us - estop_nack_us_ >= REPEAT_GAP_US) estop_nack_blocked_ = false;
    if (overflow_fault_blocked_ && now_us - overflow_fault_us_ >= REPEAT_GAP_US) {
        overflow_fault_blocked_ = false;
    }

    // Timers before input: after a stall, a passed watchdog deadline trips (and is reported)
    // before a MOTOR that was buffered meanwhile is handled.
    check_watchdog(now_us);
    uint16_t sums[CHANNELS];
    const bool finished = sampling_ && hal_adc_poll(sums);
    const uint8_t finished_k = acq_oversample_;
    const uint32_t finished_us = sample_time_us_;
    if (finished) sampling_ = false;
    if (state_ != BOOT) schedule_sample(now_us);  // the next acquisition starts first ...
    if (finished) on_sample(sums, finished_k, finished_us);  // ... then this one is processed
}

void Board::poll(uint32_t now_us) {
    poll_timers(now_us);
    poll_input(now_us);
}

void Board::poll_input(uint32_t now_us) {
    check_watchdog(now_us);
    uint8_t byte;
    bool cut;
    // With 12 channels a byte's handling can take as long as its 40 us on the wire, so this
    // loop could stay here for a whole 30-byte MOTOR while an acquisition has finished, and arm
    // the next one late (seen in simavr at 200 Hz): there it yields to poll_timers() then.
    for (uint8_t n = 0; n < MAX_RX_BYTES_PER_POLL && !(CHANNELS > 8 && n && hal_adc_done()) &&
                        hal_rx_read(&byte, &cut);
         ++n) {
        if (cut) {
            estop_cut_ = true;
            estop_frames_at_cut_ = estop_frames_;
        }
        decoder_.push(byte);
        last_rx_us_ = now_us;
        drain_decoder(now_us);
        release_estop_cut();
    }
    // A LEN-like byte left by garbage makes step 2 wait for bytes that may never come, and
    // holds back the frames queued behind it (an ESTOP!). Once the line has been idle for
    // RX_STALL_US, nothing is in transit: drop the head and re-test until the buffer is empty.
    while (decoder_.pending() && now_us - last_rx_us_ >= RX_STALL_US) {
        decoder_.drop_head();
        drain_decoder(now_us);
    }
    release_estop_cut();

    if (hal_rx_take_overflow()) {
        rx_overflow_since_telemetry_ = true;
        if (!overflow_fault_blocked_) {
            overflow_fault_blocked_ = true;
            overflow_fault_us_ = now_us;
            send_fault(FAULT_RX_OVERFLOW, FAULT_CHANNEL_BOARD, 0, now_us);
        }
    }
}

uint32_t Board::quiet_us(uint32_t now_us) const {
    if (state_ == BOOT || !sampling_) return 0;  // the next acquisition is to be armed
    int32_t until = 0x7FFFFFFF;  // the armed acquisition wakes the loop when it is done
    if (state_ == ARMED && watchdog_armed_ && !watchdog_tripped_) {
        const int32_t dog = watchdog_due_us(now_us);
        if (dog < until) until = dog;
    }
    if (decoder_.pending()) {
        const int32_t stall = (int32_t)(last_rx_us_ + RX_STALL_US - now_us);
        if (stall < until) until = stall;
    }
    return until > 0 ? (uint32_t)until : 0;
}

void Board::drain_decoder(uint32_t now_us) {
    FrameView f;
    Decoder::Event ev;
    while ((ev = decoder_.poll(f)) != Decoder::NONE) {
        if (ev == Decoder::FRAME) {
            handle_frame(f, now_us);
        } else {
            send_nack(f, NACK_UNKNOWN_TYPE);
        }
    }
}

// R-ESTOP-ISR: the outputs the receive interrupt switched off stay off until the decoder has
// decided on that frame: accepted as an ESTOP (latched: they stay 0), or not a frame at all
// once the decoder has let go of its bytes (they lay inside another frame, or garbage): then
// the sequencer drives the commanded duties again, glitch-free (pwm_seq forced_off).
void Board::release_estop_cut() {
    if (!estop_cut_) return;
    if (estop_frames_ == estop_frames_at_cut_ && decoder_.pending()) return;  // undecided
    estop_cut_ = false;
    hal_estop_cut_release();
}

// ---------------------------------------------------------------- messages

void Board::handle_frame(const FrameView& f, uint32_t now_us) {
    switch (f.type) {
        case HELLO: {
            Hello m;
            unpack_hello(f.payload, m);
            memset(commanded_, 0, sizeof commanded_);
            watchdog_tripped_ = false;
            // R-WATCHDOG: nothing drives until a MOTOR, so nothing to stop: a host repeating
            // HELLO to a board it cannot hear (R-HELLO-REPEAT) trips nothing
            watchdog_armed_ = false;
            if (m.protocol_version == PROTOCOL_VERSION) {
                state_ = ARMED;  // the sample grid runs on: HELLO does not re-phase it
                apply_outputs();
                send_identify();
            } else {
                state_ = WAIT_HELLO;
                apply_outputs();
                send_identify();
                send_nack(f, NACK_VERSION);
            }
            break;
        }
        case MOTOR: {
            if (state_ != ARMED) {
                send_nack(f, NACK_NOT_ARMED);
                break;
            }
            if (estop_) {
                if (!estop_nack_blocked_) {
                    estop_nack_blocked_ = true;
                    estop_nack_us_ = now_us;
                    send_nack(f, NACK_ESTOP_LATCHED);
                }
                break;
            }
            Motor m;
            unpack_motor(f.payload, m);
            if (!motor_valid(m)) {
                send_nack(f, NACK_BAD_VALUE);
                break;
            }
            memcpy(commanded_, m.duty, sizeof commanded_);
            last_motor_seq_ = f.seq;
            last_motor_us_ = now_us;
            watchdog_tripped_ = false;
            watchdog_armed_ = true;
            apply_outputs();
            break;
        }
        case CONFIG: {
            if (state_ != ARMED) {
                send_nack(f, NACK_NOT_ARMED);
                break;
            }
            Config c;
            unpack_config(f.payload, c);
            if (!config_valid(c)) {
                send_nack(f, NACK_BAD_VALUE);
                break;
            }
            const bool rate_changed = c.sample_rate_hz != cfg_.sample_rate_hz;
            cfg_ = c;  // applies at once; soft limits and rails from the next sample
            choose_adc_clock();
            if (rate_changed) {  // next instant: one new period on (an armed one is dropped)
                restart_sample_grid(now_us);
                if (sampling_ && hal_adc_disarm()) sampling_ = false;
            }
            send_ack(f);
            break;
        }
        case ESTOP: {
            ++estop_frames_;
            zero_outputs_now();  // before anything else, the ACK included
            memset(commanded_, 0, sizeof commanded_);
            const bool newly = !estop_;
            estop_ = true;
            send_ack(f);
            if (newly) send_fault(FAULT_ESTOP, FAULT_CHANNEL_BOARD, 0, now_us);
            break;
        }
        case CLEAR: {
            if (estop_button_) {  // R-ESTOP-BUTTON: released only with the button up
                send_nack(f, NACK_ESTOP_LATCHED);
                break;
            }
            estop_ = false;
            rail_mask_ = 0;
            estop_nack_blocked_ = false;
            memset(commanded_, 0, sizeof commanded_);  // outputs stay 0 until the next MOTOR
            apply_outputs();
            send_ack(f);
            break;
        }
        case PING: {
            Ping m;
            unpack_ping(f.payload, m);
            Pong r;
            r.token = m.token;
            r.board_time_us = hal_clock_us();  // now, not the start of this pass
            uint8_t p[PONG_SIZE];
            send(PONG, p, pack_pong(r, p), false);
            break;
        }
        default:
            break;  // the decoder only hands out known types
    }
}

// ---------------------------------------------------------------- safety

// R-WATCHDOG (protocol.md §1.5): the trip comes watchdog_ms after the later of the last valid
// MOTOR and the last byte received (a silent host), but at the latest WATCHDOG_HARD_FACTOR x
// watchdog_ms after the last valid MOTOR, whatever arrives. Microseconds until then (<= 0: due).
// The common case (a MOTOR within watchdog_ms) costs what a single deadline did: the main loop
// runs this on every pass.
int32_t Board::watchdog_due_us(uint32_t now_us) const {
    const uint32_t timeout_us = (uint32_t)cfg_.watchdog_ms * 1000u;
    const int32_t motor_due = (int32_t)(last_motor_us_ + timeout_us - now_us);
    if (motor_due > 0) return motor_due;
    const int32_t silent_due = (int32_t)(last_rx_us_ + timeout_us - now_us);
    const int32_t hard_due = motor_due + (int32_t)((WATCHDOG_HARD_FACTOR - 1u) * timeout_us);
    return silent_due < hard_due ? silent_due : hard_due;
}

void Board::check_watchdog(uint32_t now_us) {
    if (state_ != ARMED || !watchdog_armed_ || watchdog_tripped_) return;
    if (watchdog_due_us(now_us) > 0) return;
    const uint32_t elapsed_us = now_us - last_motor_us_;
    watchdog_tripped_ = true;
    apply_outputs();
    const uint32_t elapsed_ms = elapsed_us / 1000u;
    send_fault(FAULT_WATCHDOG, FAULT_CHANNEL_BOARD,
               (uint16_t)(elapsed_ms > 0xFFFFu ? 0xFFFFu : elapsed_ms), now_us);
}

void Board::apply_outputs() {
    for (uint8_t ch = 0; ch < CHANNELS; ++ch) {
        const ChannelMask bit = (ChannelMask)(1u << ch);
        int16_t duty = commanded_[ch];
        if (state_ != ARMED || estop_ || watchdog_tripped_ || !have_raw_ ||
            ((rail_mask_ | suspect_mask_) & bit)) {
            duty = 0;
        } else if (duty != 0) {
            const bool inverted = (cfg_.invert_mask & bit) != 0;
            const bool raises = (duty > 0) != inverted;
            if (raises && (at_max_mask_ & bit)) duty = 0;
            if (!raises && (at_min_mask_ & bit)) duty = 0;
        }
        if (duty != applied_[ch]) {
            applied_[ch] = duty;
            hal_set_output(ch, duty);
        }
    }
}

void Board::zero_outputs_now() {
    for (uint8_t ch = 0; ch < CHANNELS; ++ch) {
        applied_[ch] = 0;
        hal_set_output(ch, 0);
    }
}

// ---------------------------------------------------------------- sampling

void Board::advance_sample_time() {
    const uint16_t rate = cfg_.sample_rate_hz;
    next_sample_us_ += 1000000u / rate;
    next_sample_frac_ = (uint16_t)(next_sample_frac_ + 1000000u % rate);
    if (next_sample_frac_ >= rate) {
        next_sample_frac_ = (uint16_t)(next_sample_frac_ - rate);
        ++next_sample_us_;
    }
}

void Board::restart_sample_grid(uint32_t now_us) {
    next_sample_us_ = now_us;
    next_sample_frac_ = 0;
    advance_sample_time();
}

// An acquisition is 6 x (oversample + 1) conversions (one thrown away after each channel
// switch). At the datasheet's 125 kHz for full 10-bit accuracy that takes 6 x (k + 1) x 104 us;
// when that exceeds 3/4 of the sample period (500 Hz with oversample 3: 2496 us of 2000 us),
// the ADC runs at 250 kHz (52 us per conversion) instead, so the rate is sustained.
void Board::choose_adc_clock() {
    const uint32_t slow_us = (uint32_t)CHANNELS * (cfg_.oversample + 1u) * CONVERSION_US_SLOW;
    const uint32_t period_us = 1000000u / cfg_.sample_rate_hz;
    adc_fast_ = slow_us * 4u > period_us * 3u;
}

void Board::schedule_sample(uint32_t now_us) {
    if (sampling_) return;
    // With 12 channels the pass's first steps (the PWM service of 12 channels) take long
    // enough that the pass's clock may be ~100 us old: judge "far enough ahead" on a fresh one,
    // so a passed instant is skipped rather than started late.
    if (CHANNELS > 8) now_us = hal_clock_us();
    // The acquisition starts by interrupt at its instant (hal_adc_arm), not at a pass of this
    // loop. The next one is armed once the previous one is done: an instant that came due
    // while it ran (or during a stall) is skipped, so every sample stays on the t0 + k / rate
    // grid (the host sees a board_time_us step of two periods).
    while ((int32_t)(next_sample_us_ - now_us) < ARM_LEAD_US) advance_sample_time();
    sample_time_us_ = next_sample_us_;  // TELEMETRY's board_time_us: the instant on the grid
    advance_sample_time();
    acq_oversample_ = cfg_.oversample;
    sampling_ = true;
    hal_adc_arm(sample_time_us_, acq_oversample_, adc_fast_);
}

void Board::on_sample(const uint16_t sums[CHANNELS], uint8_t k, uint32_t time_us) {
    for (uint8_t ch = 0; ch < CHANNELS; ++ch) {
        // floor(16 * sum / k) in 16-bit arithmetic: 16*sum = 16*(q*k + r).
        const uint16_t q = (uint16_t)(sums[ch] / k);
        const uint8_t r = (uint8_t)(sums[ch] % k);
        raw_[ch] = (uint16_t)((q << 4) + (uint8_t)((uint8_t)(r << 4) / k));
    }
    have_raw_ = true;

    // R-ESTOP-BUTTON: the hardware e-stop's normally-closed contact feeds the six SoftPots, so
    // every channel at the low rail at once is the button pressed (or its wire cut), not six
    // sensor faults: latch the emergency stop, and judge no rail or limit on this sample.
    bool pressed = true;
    for (uint8_t ch = 0; ch < CHANNELS; ++ch) pressed = pressed && raw_[ch] <= cfg_.rail_low;
    if (pressed) {
        const bool newly = !estop_button_;
        estop_button_ = true;
        low_seen_mask_ = 0;  // the button's samples confirm no sensor fault
        suspect_mask_ = 0;
        estop_ = true;
        memset(commanded_, 0, sizeof commanded_);
        apply_outputs();
        if (newly) send_fault(FAULT_ESTOP_BUTTON, FAULT_CHANNEL_BOARD, 0, time_us);
        if (state_ == ARMED) send_telemetry(time_us);
        return;
    }
    estop_button_ = false;

    // R-RAIL-CONFIRM: the channels are converted one after the other, so a press (or release)
    // of the button during an acquisition reads some channels at the low rail and not the
    // others. A channel newly at the low rail is therefore held at 0 at once but latched (and
    // reported) only when the next sample confirms it; the high rail latches at once.
    ChannelMask low = 0;
    ChannelMask high = 0;
    for (uint8_t ch = 0; ch < CHANNELS; ++ch) {
        if (raw_[ch] <= cfg_.rail_low) low |= (ChannelMask)(1u << ch);
        if (raw_[ch] >= cfg_.rail_high) high |= (ChannelMask)(1u << ch);
    }
    const ChannelMask new_rail = (ChannelMask)((high | (low & low_seen_mask_)) & ~rail_mask_);
    suspect_mask_ = (ChannelMask)(low & ~low_seen_mask_ & ~rail_mask_);
    low_seen_mask_ = low;

    ChannelMask new_limit = 0;
    ChannelMask limit = 0;
    for (uint8_t ch = 0; ch < CHANNELS; ++ch) {
        const ChannelMask bit = (ChannelMask)(1u << ch);
        const uint16_t raw = raw_[ch];
        // A limit is held from the reading reaching it until it is back inside by the
        // hysteresis (protocol.md §1.5), so noise at the boundary neither chatters the drive
        // nor repeats the FAULT. A rail-latched (or suspect) channel's reading is not trusted.
        if ((rail_mask_ | new_rail | suspect_mask_) & bit) {
            at_max_mask_ = (ChannelMask)(at_max_mask_ & ~bit);
            at_min_mask_ = (ChannelMask)(at_min_mask_ & ~bit);
            continue;
        }
        if (raw >= cfg_.soft_max[ch]) {
            at_max_mask_ |= bit;
        } else if ((uint16_t)(raw + SOFT_LIMIT_HYSTERESIS) < cfg_.soft_max[ch]) {
            at_max_mask_ = (ChannelMask)(at_max_mask_ & ~bit);
        }
        if (raw <= cfg_.soft_min[ch]) {
            at_min_mask_ |= bit;
        } else if (raw > (uint16_t)(cfg_.soft_min[ch] + SOFT_LIMIT_HYSTERESIS)) {
            at_min_mask_ = (ChannelMask)(at_min_mask_ & ~bit);
        }
        limit |= (ChannelMask)((at_max_mask_ | at_min_mask_) & bit);
    }
    new_limit = (ChannelMask)(limit & ~limit_mask_);
    rail_mask_ |= new_rail;
    limit_mask_ = limit;

    apply_outputs();  // the pins first, then the reports

    for (uint8_t ch = 0; ch < CHANNELS; ++ch) {
        const ChannelMask bit = (ChannelMask)(1u << ch);
        if (new_rail & bit) send_fault(FAULT_SENSOR_RAIL, ch, raw_[ch], time_us);
        if (new_limit & bit) send_fault(FAULT_SOFT_LIMIT, ch, raw_[ch], time_us);
    }
    if (state_ == ARMED) send_telemetry(time_us);
}

// ---------------------------------------------------------------- transmit

bool Board::send(uint8_t type, const uint8_t* payload, uint8_t n, bool droppable) {
    uint8_t frame[MAX_FRAME_LEN];
    const uint8_t len = encode_frame(frame, tx_seq_, type, payload, n);
    if (droppable && hal_tx_room() < len) {
        ++telemetry_dropped_;
        return false;  // never sent, so it takes no SEQ
    }
    hal_tx_write(frame, len);
    ++tx_seq_;
    return true;
}

void Board::send_identify() {
    Identify m;
    m.protocol_version = PROTOCOL_VERSION;
    m.build_id = build_id_;
    m.channel_count = CHANNELS;
    m.adc_max = ADC_MAX;
    m.sample_rate_hz = cfg_.sample_rate_hz;
    m.oversample = cfg_.oversample;
    m.watchdog_ms = cfg_.watchdog_ms;
    m.reset_cause = reset_cause_;
    uint8_t p[IDENTIFY_SIZE];
    send(IDENTIFY, p, pack_identify(m, p), false);
}

void Board::send_ack(const FrameView& f) {
    Ack m;
    m.acked_seq = f.seq;
    m.acked_type = f.type;
    uint8_t p[ACK_SIZE];
    send(ACK, p, pack_ack(m, p), false);
}

void Board::send_nack(const FrameView& f, uint8_t code) {
    Nack m;
    m.acked_seq = f.seq;
    m.acked_type = f.type;
    m.code = code;
    uint8_t p[NACK_SIZE];
    send(NACK, p, pack_nack(m, p), false);
}

void Board::send_fault(uint8_t code, uint8_t channel, uint16_t detail, uint32_t time_us) {
    Fault m;
    m.code = code;
    m.channel = channel;
    m.detail = detail;
    m.board_time_us = time_us;
    uint8_t p[FAULT_SIZE];
    send(FAULT, p, pack_fault(m, p), false);
}

void Board::send_telemetry(uint32_t time_us) {
    Telemetry m;
    m.board_time_us = time_us;
    for (uint8_t ch = 0; ch < CHANNELS; ++ch) {
        m.raw[ch] = raw_[ch];
        // R-TELEMETRY-DUTY: what the pins drive, not what was asked (0 while the sequencer
        // holds a reversal low, and for 1..3 per mille, whose compare value is 0)
        m.duty[ch] = hal_output_driving(ch) ? applied_[ch] : 0;
    }
    m.state_flags = state_flags();
    m.rail_mask = rail_mask_;
    m.limit_mask = limit_mask_;
    m.last_motor_seq = last_motor_seq_;
    uint8_t p[TELEMETRY_SIZE];
    if (send(TELEMETRY, p, pack_telemetry(m, p), true)) rx_overflow_since_telemetry_ = false;
}
