// Glitch-free PWM/direction sequencing for the six channels (fast PWM, non-inverting).
//
// Why this is needed: in fast PWM the compare value OCRx is double-buffered and only takes
// effect at BOTTOM, and while a compare output is disconnected from its pin (COMx1 = 0) its
// output latch keeps the state it had. Writing DIR and a new OCRx and reconnecting at once
// (the obvious code) can therefore drive the old, larger duty in the new direction for up to
// one PWM period (1.024 ms): +1000 -> -100 gave up to ~1 ms of full drive backwards.
//
// The rules, per channel:
//   * Stopping (duty 0, a reversal, ESTOP) disconnects the output at once: the pin goes to its
//     PORT level, 0. The latch state at that instant is read from the pin first and OCRx is set
//     to 0.
//   * A latch frozen high is cleared before the channel may drive again: after one period
//     (OCRx = 0 is then in effect) the compare output is reconnected with the pin switched to
//     input (it is held low by the board's pull-down, see cablectl.ino), and after another full
//     period, at a counter value away from BOTTOM, disconnected again: the latch is now low.
//   * A channel only (re)connects with its latch low, so its pin stays low until the next
//     BOTTOM, where the new OCRx (written before connecting) takes effect: the first pulse has
//     exactly the new duty. DIR changes only while the output is disconnected and low, and a
//     channel that stopped less than one PWM period ago (DEAD_TIME_US) waits before it drives
//     again: at a reversal the pin is low for at least one full period.
// Everything is non-blocking: pwm_service() (every main-loop pass) moves pending channels on.
#ifndef CABLECTL_PWM_SEQ_H
#define CABLECTL_PWM_SEQ_H

#include <stdint.h>

namespace pwm {

const uint32_t PERIOD_US = 1024;     // 16 MHz / 64 / 256
const uint32_t DEAD_TIME_US = 1100;  // > one period

// Request signed duty (per mille, -1000..+1000) on channel ch at board time now_us.
void set(uint8_t ch, int16_t duty_permille, uint32_t now_us);
// Move pending channels on (latch clearing, dead time); call every main-loop pass.
void service(uint32_t now_us);
// The 8-bit compare value for |duty| (|duty| x 255 / 1000).
uint8_t compare_value(int16_t duty_permille);
// True if channel ch drives (or waits to drive) a non-zero duty.
bool active(uint8_t ch);
// True if channel ch's output is connected and driving (not stopped, waiting or clearing).
bool driving(uint8_t ch);
// True if a channel waits for service() (latch clearing, dead time): the loop must not idle.
bool pending();
// Every compare output was switched off behind the sequencer's back (the receive interrupt's
// ESTOP): each channel's latch is unknown, so each is cleared as if frozen high before it may
// drive again; what was requested stays requested.
void forced_off(uint32_t now_us);
// Forget every channel's state (the host harness between runs; the chip resets instead).
void reset();

}  // namespace pwm

// The hardware operations the sequencer uses (hal_avr.cpp on the chip, the host harness's
// model of the timers on the PC). ch is 0..5.
void pwm_hw_lock();                       // block interrupts (nestable pairs not needed)
void pwm_hw_unlock();
bool pwm_hw_pin_high(uint8_t ch);         // the pin level now (PINx)
void pwm_hw_connect(uint8_t ch, bool on); // COMx1: compare output drives the pin
void pwm_hw_pin_output(uint8_t ch, bool output);  // DDR bit of the PWM pin
void pwm_hw_write_ocr(uint8_t ch, uint8_t v);     // buffered: in effect from the next BOTTOM
uint8_t pwm_hw_counter(uint8_t ch);       // TCNT of the channel's timer
void pwm_hw_write_dir(uint8_t ch, bool positive);

#endif  // CABLECTL_PWM_SEQ_H
