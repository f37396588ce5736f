// PWM/direction sequencing: see pwm_seq.h.
#include "pwm_seq.h"

#include "proto.h"

namespace pwm {
namespace {

enum State : uint8_t {
    OFF_LOW,   // disconnected, latch low: may connect (after the dead time)
    OFF_HIGH,  // disconnected, latch frozen high: must be cleared first
    CLEANING,  // connected with the pin as input, waiting for the latch to go low
    ON,        // connected, driving
};

struct Channel {
    uint8_t state;
    int8_t dir;        // direction driven while ON
    int8_t want_dir;   // requested: +1 / -1, or 0 for stopped
    uint8_t want_v;
    uint32_t since_us;  // last stop (OFF_*), or start of cleaning
};

Channel chans[proto::CHANNELS];  // zero-initialised: OFF_LOW, nothing wanted, stopped "at time 0"
bool started[proto::CHANNELS];   // a channel never stopped needs no dead time

void stop(uint8_t ch, uint32_t now_us) {
    Channel& c = chans[ch];
    if (c.state == ON) {
        pwm_hw_lock();
        const uint8_t before = pwm_hw_counter(ch);
        const bool pin = pwm_hw_pin_high(ch);  // the latch, as the pin shows it ...
        pwm_hw_connect(ch, false);             // pin -> PORT = 0, now
        // ... unless a BOTTOM (which sets the latch) fell between the read and the disconnect,
        // a few cycles apart: the counter wrapped then. Taken as high: cleared to be sure.
        const bool high = pin || pwm_hw_counter(ch) < before;
        pwm_hw_unlock();
        pwm_hw_write_ocr(ch, 0);
        c.state = high ? OFF_HIGH : OFF_LOW;
        c.since_us = now_us;
        started[ch] = true;
    }
}

void step(uint8_t ch, uint32_t now_us) {
    Channel& c = chans[ch];
    switch (c.state) {
        case OFF_HIGH:
            if (now_us - c.since_us < PERIOD_US + 76) return;  // OCRx = 0 is in effect
            pwm_hw_pin_output(ch, false);  // the pull-down holds the line low meanwhile
            pwm_hw_connect(ch, true);      // the latch runs again: low from the next compare
            c.state = CLEANING;
            c.since_us = now_us;
            return;
        case CLEANING: {
            if (now_us - c.since_us < PERIOD_US + 76) return;  // a compare match has passed
            pwm_hw_lock();
            const uint8_t n = pwm_hw_counter(ch);
            // with OCRx = 0 the latch is high only for the tick after BOTTOM
            const bool low = n >= 2 && n <= 250;
            if (low) {
                pwm_hw_connect(ch, false);
                pwm_hw_pin_output(ch, true);
            }
            pwm_hw_unlock();
            if (low) c.state = OFF_LOW;  // keeps since_us: the stop was longer ago anyway
            return;
        }
        case OFF_LOW:
            if (c.want_dir == 0) return;
            if (started[ch] && now_us - c.since_us < DEAD_TIME_US) return;
            pwm_hw_write_dir(ch, c.want_dir > 0);  // the pin is low: DIR may change
            pwm_hw_write_ocr(ch, c.want_v);        // in effect at the next BOTTOM ...
            pwm_hw_connect(ch, true);              // ... where the low latch is first set
            c.dir = c.want_dir;
            c.state = ON;
            return;
        default:
            return;
    }
}

}  // namespace

uint8_t compare_value(int16_t duty_permille) {
    uint16_t mag = (uint16_t)(duty_permille < 0 ? -duty_permille : duty_permille);
    if (mag > 1000) mag = 1000;
    return (uint8_t)((mag * 51u) / 200u);  // = mag * 255 / 1000, in 16 bits
}

void set(uint8_t ch, int16_t duty_permille, uint32_t now_us) {
    if (ch >= proto::CHANNELS) return;
    Channel& c = chans[ch];
    const uint8_t v = compare_value(duty_permille);
    if (v == 0) {
        // A compare value of 0 still gives a one-tick spike each period: disconnect instead.
        c.want_dir = 0;
        c.want_v = 0;
        stop(ch, now_us);
        return;
    }
    const int8_t dir = duty_permille > 0 ? 1 : -1;
    c.want_dir = dir;
    c.want_v = v;
    if (c.state == ON && c.dir == dir) {
        pwm_hw_write_ocr(ch, v);  // same direction: an ordinary, buffered duty change
        return;
    }
    stop(ch, now_us);  // a reversal: stop first (nothing happens if not driving)
    step(ch, now_us);
}

void service(uint32_t now_us) {
    for (uint8_t ch = 0; ch < proto::CHANNELS; ++ch) step(ch, now_us);
}

void forced_off(uint32_t now_us) {
    for (uint8_t ch = 0; ch < proto::CHANNELS; ++ch) {
        Channel& c = chans[ch];
        pwm_hw_write_ocr(ch, 0);
        c.state = OFF_HIGH;
        c.since_us = now_us;
        started[ch] = true;
    }
}

bool driving(uint8_t ch) { return ch < proto::CHANNELS && chans[ch].state == ON; }

bool active(uint8_t ch) { return ch < proto::CHANNELS && chans[ch].want_dir != 0; }

bool pending() {
    for (uint8_t ch = 0; ch < proto::CHANNELS; ++ch) {
        const Channel& c = chans[ch];
        if (c.state == OFF_HIGH || c.state == CLEANING) return true;
        if (c.state == OFF_LOW && c.want_dir != 0) return true;
    }
    return false;
}

void reset() {
    for (uint8_t ch = 0; ch < proto::CHANNELS; ++ch) {
        chans[ch] = Channel();
        started[ch] = false;
    }
}

}  // namespace pwm
