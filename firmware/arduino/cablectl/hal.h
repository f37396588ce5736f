// The hardware the board logic (board.cpp) needs, as a handful of free functions.
//
// hal_avr.cpp implements them on the Uno (registers and ISRs); the host test harness
// (firmware/host/harness.cpp) implements them with fakes driven by a fake clock. Chosen at
// link time, so the AVR build pays nothing for the indirection.
#ifndef CABLECTL_HAL_H
#define CABLECTL_HAL_H

#include <stdint.h>

// Drive channel `ch` (0..5) with a signed duty in per mille (-1000..+1000): the sign selects
// the direction pin, |duty| x 255 / 1000 the 8-bit PWM compare value. 0 turns the PWM off at
// once; a reversal or a restart is sequenced glitch-free (pwm_seq.h).
void hal_set_output(uint8_t ch, int16_t duty_permille);

// True if channel `ch`'s pins drive a duty now: its output is connected with a non-zero
// compare value (not while a stop, a reversal's dead time or a latch clearing holds it low).
bool hal_output_driving(uint8_t ch);

// The board clock now (micros() on the chip), for a reply that reports the time it is made.
uint32_t hal_clock_us();

// Move pending output changes on (pwm_seq.h); the board calls it on every pass.
void hal_output_service(uint32_t now_us);

// Arm one acquisition to start at board time `start_us` (the sample instant), by interrupt,
// whatever the main loop is doing then (protocol.md R-GRID): per SoftPot input 0..5, one
// conversion that is thrown away (the sample-and-hold settles on the new channel) and then
// `oversample` 10-bit conversions that are summed. `fast`: 250 kHz ADC clock, not 125 kHz.
void hal_adc_arm(uint32_t start_us, uint8_t oversample, bool fast);

// Cancel an armed acquisition that has not started; false if it has (it then completes).
bool hal_adc_disarm();

// True once, when the armed acquisition has finished; then `sums[ch]` holds the sum of its
// `oversample` conversions of channel ch (at most 16 x 1023).
bool hal_adc_poll(uint16_t sums[]);

// True if the armed acquisition has finished (hal_adc_poll() would take it), leaving it there.
bool hal_adc_done();

// Next received byte, if any. `*estop_cut` is set when the receive interrupt took this byte
// for the last one of an ESTOP frame and has switched every output off already
// (protocol.md R-ESTOP-ISR); the outputs then stay off until hal_estop_cut_release().
bool hal_rx_read(uint8_t* byte, bool* estop_cut);

// The board has decided on the ESTOP the receive interrupt saw (accepted it, or found it was
// none): the outputs may be driven again, as the board sets them.
void hal_estop_cut_release();

// True (once) if received bytes were lost since the last call: the RX queue was full or the
// UART overran.
bool hal_rx_take_overflow();

// Free space in the transmit queue, in bytes.
uint8_t hal_tx_room();

// Queue `len` bytes for transmission; waits for room if the queue is full.
void hal_tx_write(const uint8_t* data, uint8_t len);

#endif  // CABLECTL_HAL_H
