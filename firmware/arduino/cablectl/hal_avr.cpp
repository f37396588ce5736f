// hal.h on the Arduino Uno (ATmega328P) and the Arduino Mega 2560 (ATmega2560), both 16 MHz:
// PWM and direction pins, interrupt-driven ADC acquisition, a direct USART driver, the
// hardware watchdog and the reset cause. The build's -mmcu selects the board; what differs
// (pins, timers, the ADC's channel select, the USART vectors, the bootloader's reset-cause
// hand-over) is under `#if CABLECTL_MEGA`, the rest is shared.
//
// Uno pin map (also in cablectl.ino and firmware/README.md):
//
//   channel  PWM pin (timer output)  DIR pin  SoftPot
//   0        D3   (OC2B)             D2       A0
//   1        D5   (OC0B)             D4       A1
//   2        D6   (OC0A)             D7       A2
//   3        D9   (OC1A)             D8       A3
//   4        D10  (OC1B)             D12      A4
//   5        D11  (OC2A)             D13      A5
//
// Timers: Timer0 is left exactly as the Arduino core sets it up (fast PWM, /64, 976.6 Hz):
// millis()/micros() depend on its overflow interrupt. Timer1 and Timer2 come up in
// phase-correct mode (490 Hz); they are switched to fast 8-bit PWM with the same /64
// prescaler, so all six channels run at the same 976.6 Hz and the same compare value gives
// the same drive on every amplifier. Every compare unit of the three timers drives a PWM
// pin, so none is left to time the samples: the sample instants are scheduled on micros()
// (board.cpp), and the conversions then run back to back from the ADC interrupt.
//
// Mega 2560 pin map (12 channels; also in firmware/README.md):
//
//   channel  PWM pin (timer output)  DIR pin     SoftPot
//   0        D2   (OC3B, PE4)        D22 (PA0)   A0
//   1        D3   (OC3C, PE5)        D23 (PA1)   A1
//   2        D5   (OC3A, PE3)        D24 (PA2)   A2
//   3        D6   (OC4A, PH3)        D25 (PA3)   A3
//   4        D7   (OC4B, PH4)        D26 (PA4)   A4
//   5        D8   (OC4C, PH5)        D27 (PA5)   A5
//   6        D9   (OC2B, PH6)        D28 (PA6)   A6
//   7        D10  (OC2A, PB4)        D29 (PA7)   A7
//   8        D11  (OC1A, PB5)        D30 (PC7)   A8  (ADC8: MUX5 in ADCSRB)
//   9        D12  (OC1B, PB6)        D31 (PC6)   A9
//   10       D46  (OC5A, PL3)        D32 (PC5)   A10
//   11       D45  (OC5B, PL4)        D33 (PC4)   A11
//
// Timer0 (and so D4/D13, its outputs) is left to millis()/micros() as on the Uno; D13 keeps
// the LED. Timers 1, 3, 4 and 5 run fast 8-bit PWM (WGM 5) and Timer2 fast PWM (WGM 3), all
// /64: every channel at 976.6 Hz, as on the Uno. D0/D1 (USART0) are the link.
//
// Why not HardwareSerial: it drops bytes silently when its RX buffer is full and never
// reports a UART overrun, but FAULT RX_OVERFLOW must be reported; and its write() blocks
// when the TX buffer is full, whereas telemetry must be dropped instead. The driver below
// counts both kinds of loss and lets the caller check the free TX space first.
#if defined(__AVR__)

#include <avr/interrupt.h>
#include <avr/io.h>
#include <avr/wdt.h>
#include <util/crc16.h>
#include <Arduino.h>

#include "hal.h"
#include "hal_avr.h"
#include "proto.h"
#include "pwm_seq.h"

#if defined(__AVR_ATmega2560__)
#define CABLECTL_MEGA 1
#elif defined(__AVR_ATmega328P__)
#define CABLECTL_MEGA 0
#else
#error "cablectl's hal_avr.cpp supports the ATmega328P (Uno) and the ATmega2560 (Mega 2560)"
#endif

using proto::CHANNELS;

// ---------------------------------------------------------------- reset cause

// Saved by hal_capture_reset() in .init0, the first code after the reset vector, and kept in
// .noinit so the C runtime does not clear them before setup(). External linkage: the
// assembly below writes them, so the compiler must not assume they keep their value.
uint8_t cablectl_mcusr_at_boot __attribute__((section(".noinit")));
uint8_t cablectl_r2_at_boot __attribute__((section(".noinit")));
static uint32_t wdt_fired_marker __attribute__((section(".noinit")));
static uint32_t warm_marker __attribute__((section(".noinit")));
static const uint32_t WDT_FIRED_MAGIC = 0x57445446UL;  // "WDTF"
static const uint32_t WARM_MAGIC = 0x5741524DUL;       // "WARM": RAM kept since a previous run

// .init0 runs before anything has touched the registers: save R2 (Optiboot >= 5 hands the
// reset flags over in R2 after clearing MCUSR) and MCUSR, clear MCUSR (a set WDRF keeps the
// watchdog enabled) and stop a watchdog still running from before the reset. R2 is reserved
// for this in the whole build (-ffixed-r2, firmware/Makefile) and zeroed here, so after a
// reset that no bootloader handed flags over for, R2 reads 0 and is ignored.
void hal_capture_reset() __attribute__((naked, used, section(".init0")));
void hal_capture_reset() {
    __asm__ __volatile__(
        "sts cablectl_r2_at_boot, r2\n\t"
        "in r2, %[mcusr]\n\t"
        "sts cablectl_mcusr_at_boot, r2\n\t"
        "clr r2\n\t"
        "out %[mcusr], r2\n\t"
        "ldi r24, %[wdce_wde]\n\t"
        "sts %[wdtcsr], r24\n\t"
        "sts %[wdtcsr], r2\n\t"
        :
        : [mcusr] "I"(_SFR_IO_ADDR(MCUSR)), [wdtcsr] "n"(_SFR_MEM_ADDR(WDTCSR)),
          [wdce_wde] "M"(_BV(WDCE) | _BV(WDE))
        : "r24");
}

uint8_t hal_reset_cause() {
#if CABLECTL_MEGA
    // The Mega 2560's stk500v2 bootloader (with Arduino's "issue 181" watchdog fix) reads
    // MCUSR, clears it, stops the watchdog and, after a watchdog reset, jumps straight to the
    // sketch; it hands nothing over in R2 (which its own code may have used for anything). So:
    // 1. MCUSR, which holds the flags only without a bootloader (ISP-flashed), reads 0 through
    //    it. 2. R2 is ignored. 3. The marker the watchdog interrupt leaves (a hang with
    //    interrupts enabled). Limit: through the bootloader a hang with interrupts blocked
    //    loses the watchdog cause (reads 0), and power-on and external resets read 0 too.
    uint8_t cause = (uint8_t)(cablectl_mcusr_at_boot & 0x0F);
#else
    // 1. MCUSR itself, when no bootloader cleared it (no bootloader, or Optiboot 7 and 8,
    //    which keep it). 2. Otherwise R2, if a bootloader handed the flags over there
    //    (Optiboot 4.6 to 6.x clear MCUSR and pass it in R2) and this is a warm start (RAM
    //    kept, so R2 is the value a bootloader left, not power-on noise) -- but not its WDRF:
    //    after an external reset (DTR, at every port open) those bootloaders leave through
    //    their own watchdog, so WDRF in R2 cannot tell that from a hung sketch. 3. The marker
    //    the watchdog interrupt leaves (it ran: interrupts were enabled when the loop hung).
    // Limit: with Optiboot 4.4 (the stock Uno's, it clears MCUSR and passes nothing) and
    //    4.6 to 6.x, a hang with interrupts blocked loses the watchdog cause (reads 0).
    uint8_t cause = (uint8_t)(cablectl_mcusr_at_boot & 0x0F);
    if (cause == 0 && warm_marker == WARM_MAGIC && cablectl_r2_at_boot != 0 &&
        (cablectl_r2_at_boot & 0xF0) == 0) {
        cause = (uint8_t)(cablectl_r2_at_boot & 0x07);  // WDRF from R2: see 2. above
    }
#endif
    if (wdt_fired_marker == WDT_FIRED_MAGIC) cause |= 0x08;  // WDRF
    wdt_fired_marker = 0;
    warm_marker = WARM_MAGIC;
    return cause;
}

// ---------------------------------------------------------------- outputs (pwm_seq.h)

#if CABLECTL_MEGA
static void pwm_off_all() {
    TCCR1A &= (uint8_t) ~(_BV(COM1A1) | _BV(COM1B1));
    TCCR2A &= (uint8_t) ~(_BV(COM2A1) | _BV(COM2B1));
    TCCR3A &= (uint8_t) ~(_BV(COM3A1) | _BV(COM3B1) | _BV(COM3C1));
    TCCR4A &= (uint8_t) ~(_BV(COM4A1) | _BV(COM4B1) | _BV(COM4C1));
    TCCR5A &= (uint8_t) ~(_BV(COM5A1) | _BV(COM5B1));
}
#else
static void pwm_off_all() {
    TCCR0A &= (uint8_t) ~(_BV(COM0A1) | _BV(COM0B1));
    TCCR1A &= (uint8_t) ~(_BV(COM1A1) | _BV(COM1B1));
    TCCR2A &= (uint8_t) ~(_BV(COM2A1) | _BV(COM2B1));
}
#endif

static uint8_t saved_sreg;
void pwm_hw_lock() {
    saved_sreg = SREG;
    cli();
}
void pwm_hw_unlock() { SREG = saved_sreg; }

#if CABLECTL_MEGA
// The PWM pin of each channel, as in the pin map at the top.
bool pwm_hw_pin_high(uint8_t ch) {
    switch (ch) {
        case 0: return PINE & _BV(PE4);
        case 1: return PINE & _BV(PE5);
        case 2: return PINE & _BV(PE3);
        case 3: return PINH & _BV(PH3);
        case 4: return PINH & _BV(PH4);
        case 5: return PINH & _BV(PH5);
        case 6: return PINH & _BV(PH6);
        case 7: return PINB & _BV(PB4);
        case 8: return PINB & _BV(PB5);
        case 9: return PINB & _BV(PB6);
        case 10: return PINL & _BV(PL3);
        case 11: return PINL & _BV(PL4);
        default: return false;
    }
}

static volatile bool estop_cut;  // the RX interrupt switched the outputs off (R-ESTOP-ISR)

static inline void set_bits(volatile uint8_t& reg, uint8_t mask, bool on) {
    if (on) reg |= mask; else reg &= (uint8_t)~mask;
}

void pwm_hw_connect(uint8_t ch, bool on) {
    // atomic: the RX interrupt's ESTOP clears these same registers (read-modify-write)
    const uint8_t sreg = SREG;
    cli();
    if (!(on && estop_cut)) {  // nothing drives until the board has seen that ESTOP
        switch (ch) {
            case 0: set_bits(TCCR3A, _BV(COM3B1), on); break;
            case 1: set_bits(TCCR3A, _BV(COM3C1), on); break;
            case 2: set_bits(TCCR3A, _BV(COM3A1), on); break;
            case 3: set_bits(TCCR4A, _BV(COM4A1), on); break;
            case 4: set_bits(TCCR4A, _BV(COM4B1), on); break;
            case 5: set_bits(TCCR4A, _BV(COM4C1), on); break;
            case 6: set_bits(TCCR2A, _BV(COM2B1), on); break;
            case 7: set_bits(TCCR2A, _BV(COM2A1), on); break;
            case 8: set_bits(TCCR1A, _BV(COM1A1), on); break;
            case 9: set_bits(TCCR1A, _BV(COM1B1), on); break;
            case 10: set_bits(TCCR5A, _BV(COM5A1), on); break;
            case 11: set_bits(TCCR5A, _BV(COM5B1), on); break;
            default: break;
        }
    }
    SREG = sreg;
}

void pwm_hw_pin_output(uint8_t ch, bool output) {
    // DDRH and DDRL are outside the I/O space (no SBI/CBI); only the main loop writes them.
    switch (ch) {
        case 0: set_bits(DDRE, _BV(PE4), output); break;
        case 1: set_bits(DDRE, _BV(PE5), output); break;
        case 2: set_bits(DDRE, _BV(PE3), output); break;
        case 3: set_bits(DDRH, _BV(PH3), output); break;
        case 4: set_bits(DDRH, _BV(PH4), output); break;
        case 5: set_bits(DDRH, _BV(PH5), output); break;
        case 6: set_bits(DDRH, _BV(PH6), output); break;
        case 7: set_bits(DDRB, _BV(PB4), output); break;
        case 8: set_bits(DDRB, _BV(PB5), output); break;
        case 9: set_bits(DDRB, _BV(PB6), output); break;
        case 10: set_bits(DDRL, _BV(PL3), output); break;
        case 11: set_bits(DDRL, _BV(PL4), output); break;
        default: break;
    }
}

void pwm_hw_write_ocr(uint8_t ch, uint8_t v) {
    switch (ch) {
        case 0: OCR3B = v; break;
        case 1: OCR3C = v; break;
        case 2: OCR3A = v; break;
        case 3: OCR4A = v; break;
        case 4: OCR4B = v; break;
        case 5: OCR4C = v; break;
        case 6: OCR2B = v; break;
        case 7: OCR2A = v; break;
        case 8: OCR1A = v; break;
        case 9: OCR1B = v; break;
        case 10: OCR5A = v; break;
        case 11: OCR5B = v; break;
        default: break;
    }
}

uint8_t pwm_hw_counter(uint8_t ch) {
    if (ch < 3) return TCNT3L;
    if (ch < 6) return TCNT4L;
    if (ch < 8) return TCNT2;
    if (ch < 10) return TCNT1L;
    return TCNT5L;
}

void pwm_hw_write_dir(uint8_t ch, bool positive) {
    // D22..D29 are PA0..PA7, D30..D33 are PC7..PC4.
    if (ch < 8) {
        set_bits(PORTA, (uint8_t)_BV(ch), positive);
    } else if (ch < 12) {
        set_bits(PORTC, (uint8_t)_BV(15 - ch), positive);
    }
}
#else
// The PWM pin of each channel: D3 (PD3), D5 (PD5), D6 (PD6), D9 (PB1), D10 (PB2), D11 (PB3).
bool pwm_hw_pin_high(uint8_t ch) {
    switch (ch) {
        case 0: return PIND & _BV(PD3);
        case 1: return PIND & _BV(PD5);
        case 2: return PIND & _BV(PD6);
        case 3: return PINB & _BV(PB1);
        case 4: return PINB & _BV(PB2);
        case 5: return PINB & _BV(PB3);
        default: return false;
    }
}

static volatile bool estop_cut;  // the RX interrupt switched the outputs off (R-ESTOP-ISR)

void pwm_hw_connect(uint8_t ch, bool on) {
    // atomic: the RX interrupt's ESTOP clears these same registers (read-modify-write)
    const uint8_t sreg = SREG;
    cli();
    if (!(on && estop_cut)) {  // nothing drives until the board has seen that ESTOP
        switch (ch) {
            case 0: if (on) TCCR2A |= _BV(COM2B1); else TCCR2A &= (uint8_t)~_BV(COM2B1); break;
            case 1: if (on) TCCR0A |= _BV(COM0B1); else TCCR0A &= (uint8_t)~_BV(COM0B1); break;
            case 2: if (on) TCCR0A |= _BV(COM0A1); else TCCR0A &= (uint8_t)~_BV(COM0A1); break;
            case 3: if (on) TCCR1A |= _BV(COM1A1); else TCCR1A &= (uint8_t)~_BV(COM1A1); break;
            case 4: if (on) TCCR1A |= _BV(COM1B1); else TCCR1A &= (uint8_t)~_BV(COM1B1); break;
            case 5: if (on) TCCR2A |= _BV(COM2A1); else TCCR2A &= (uint8_t)~_BV(COM2A1); break;
            default: break;
        }
    }
    SREG = sreg;
}

void pwm_hw_pin_output(uint8_t ch, bool output) {
    switch (ch) {
        case 0: if (output) DDRD |= _BV(PD3); else DDRD &= (uint8_t)~_BV(PD3); break;
        case 1: if (output) DDRD |= _BV(PD5); else DDRD &= (uint8_t)~_BV(PD5); break;
        case 2: if (output) DDRD |= _BV(PD6); else DDRD &= (uint8_t)~_BV(PD6); break;
        case 3: if (output) DDRB |= _BV(PB1); else DDRB &= (uint8_t)~_BV(PB1); break;
        case 4: if (output) DDRB |= _BV(PB2); else DDRB &= (uint8_t)~_BV(PB2); break;
        case 5: if (output) DDRB |= _BV(PB3); else DDRB &= (uint8_t)~_BV(PB3); break;
        default: break;
    }
}

void pwm_hw_write_ocr(uint8_t ch, uint8_t v) {
    switch (ch) {
        case 0: OCR2B = v; break;
        case 1: OCR0B = v; break;
        case 2: OCR0A = v; break;
        case 3: OCR1A = v; break;
        case 4: OCR1B = v; break;
        case 5: OCR2A = v; break;
        default: break;
    }
}

uint8_t pwm_hw_counter(uint8_t ch) {
    switch (ch) {
        case 0: case 5: return TCNT2;
        case 1: case 2: return TCNT0;
        default: return TCNT1L;
    }
}

void pwm_hw_write_dir(uint8_t ch, bool positive) {
    switch (ch) {
        case 0: if (positive) PORTD |= _BV(PD2); else PORTD &= (uint8_t)~_BV(PD2); break;
        case 1: if (positive) PORTD |= _BV(PD4); else PORTD &= (uint8_t)~_BV(PD4); break;
        case 2: if (positive) PORTD |= _BV(PD7); else PORTD &= (uint8_t)~_BV(PD7); break;
        case 3: if (positive) PORTB |= _BV(PB0); else PORTB &= (uint8_t)~_BV(PB0); break;
        case 4: if (positive) PORTB |= _BV(PB4); else PORTB &= (uint8_t)~_BV(PB4); break;
        case 5: if (positive) PORTB |= _BV(PB5); else PORTB &= (uint8_t)~_BV(PB5); break;
        default: break;
    }
}
#endif

void hal_set_output(uint8_t ch, int16_t duty_permille) { pwm::set(ch, duty_permille, micros()); }

bool hal_output_driving(uint8_t ch) { return !estop_cut && pwm::driving(ch); }

uint32_t hal_clock_us() { return micros(); }

void hal_output_service(uint32_t now_us) {
    if (!estop_cut) pwm::service(now_us);
}

void hal_estop_cut_release() { estop_cut = false; }

// ---------------------------------------------------------------- ADC

// Per channel 0..5: one conversion thrown away right after the input switch (a lifted wiper
// held only by its pull-down cannot recharge the sample-and-hold from the previous channel
// in one sampling window), then `rounds` conversions summed.
//
// The start: every compare unit drives a PWM pin, so no timer is free to trigger the ADC at
// the instant. While an acquisition is armed, the ADC itself is the timer: it converts its
// GND input (result unused) with the prescaler that brings the instant closest (104 us steps
// while far, then 26 us, then 13 us), and the interrupt that finds the instant (about) due
// starts the acquisition: within ~16 us of the instant, whatever the main loop is doing.
static volatile uint16_t adc_sum[CHANNELS];
static volatile uint8_t adc_ch;
static volatile uint8_t adc_left;  // conversions left on this channel, the thrown-away one included
static volatile uint8_t adc_rounds;
static volatile bool adc_done;
static volatile uint8_t adc_phase;  // ADC_IDLE, ADC_ARMED (converting GND until the instant), ADC_RUNNING
static volatile uint32_t adc_start_at;
static uint8_t adc_acq_ps;  // prescaler bits of the acquisition's conversions
enum { ADC_IDLE = 0, ADC_ARMED = 1, ADC_RUNNING = 2 };

static const uint8_t ADMUX_AVCC = _BV(REFS0);  // AVcc reference, right-adjusted result
#if CABLECTL_MEGA
static const uint8_t ADMUX_GND = 0x1F;  // MUX5..0 = 011111: 0 V, a conversion as a delay
#else
static const uint8_t ADMUX_GND = 0x0F;        // MUX3..0 = 1111: 0 V, a conversion as a delay
#endif
static const uint8_t ADCSRA_BASE = _BV(ADEN) | _BV(ADIE);
static const uint8_t ADPS_125K = _BV(ADPS2) | _BV(ADPS1) | _BV(ADPS0);  // /128: 104 us
static const uint8_t ADPS_250K = _BV(ADPS2) | _BV(ADPS1);               // /64: 52 us
static const uint8_t ADPS_500K = _BV(ADPS2) | _BV(ADPS0);               // /32: 26 us
static const uint8_t ADPS_1M = _BV(ADPS2);                              // /16: 13 us

// Input `ch` (0..CHANNELS-1) for the next conversion, with the ADC idle. The Mega's ADC8..15
// have MUX5 (in ADCSRB) set; ADCSRB's other bits (auto trigger source) stay 0.
static inline void adc_select(uint8_t ch) {
#if CABLECTL_MEGA
    ADCSRB = ch >= 8 ? _BV(MUX5) : 0;
    ADMUX = ADMUX_AVCC | (ch & 7);
#else
    ADMUX = ADMUX_AVCC | ch;
#endif
}

// With the ADC idle: start the acquisition if its instant is due, else one GND conversion
// that ends nearer to it.
static void adc_tick() {
    const int32_t left_us = (int32_t)(adc_start_at - micros());
    if (left_us <= 4) {  // micros() counts in 4 us steps
        adc_phase = ADC_RUNNING;
        adc_select(0);
        ADCSRA = ADCSRA_BASE | adc_acq_ps | _BV(ADSC);
        return;
    }
    const uint8_t ps = left_us > 240 ? ADPS_125K : left_us > 40 ? ADPS_500K : ADPS_1M;
#if CABLECTL_MEGA
    ADCSRB = 0;
#endif
    ADMUX = ADMUX_AVCC | ADMUX_GND;
    ADCSRA = ADCSRA_BASE | ps | _BV(ADSC);
}

void hal_adc_arm(uint32_t start_us, uint8_t oversample, bool fast) {
    const uint8_t sreg = SREG;
    cli();
    for (uint8_t ch = 0; ch < CHANNELS; ++ch) adc_sum[ch] = 0;
    adc_ch = 0;
    adc_rounds = oversample ? oversample : 1;
    adc_left = (uint8_t)(adc_rounds + 1);
    adc_done = false;
    adc_acq_ps = fast ? ADPS_250K : ADPS_125K;
    adc_start_at = start_us;
    adc_phase = ADC_ARMED;
    if (!(ADCSRA & _BV(ADSC))) adc_tick();  // else the conversion in flight ends in a tick
    SREG = sreg;
}

bool hal_adc_disarm() {
    const uint8_t sreg = SREG;
    cli();
    const bool armed = adc_phase == ADC_ARMED;
    if (armed) adc_phase = ADC_IDLE;  // the GND conversion in flight ends unheeded
    SREG = sreg;
    return armed;
}

ISR(ADC_vect) {
    const uint8_t phase = adc_phase;
    if (phase == ADC_ARMED) {
        adc_tick();
        return;
    }
    if (phase != ADC_RUNNING) return;
    const uint16_t value = ADC;
    uint8_t ch = adc_ch;
    uint8_t left = adc_left;
    if (left <= adc_rounds) adc_sum[ch] += value;  // else: the thrown-away conversion
    if (--left == 0) {
        if (++ch == CHANNELS) {
            adc_phase = ADC_IDLE;
            adc_done = true;
            return;
        }
        adc_ch = ch;
        left = (uint8_t)(adc_rounds + 1);
        adc_select(ch);  // no conversion is running: safe to switch the input now
    }
    adc_left = left;
    ADCSRA |= _BV(ADSC);
}

bool hal_adc_done() { return adc_done; }

bool hal_adc_poll(uint16_t sums[]) {
    if (!adc_done) return false;
    for (uint8_t ch = 0; ch < CHANNELS; ++ch) sums[ch] = adc_sum[ch];
    adc_done = false;
    return true;
}

// ---------------------------------------------------------------- USART0, 250000 8N1

static const uint8_t RX_SIZE = 128;  // powers of two: the masks below
static const uint8_t TX_SIZE = 128;
static volatile uint8_t rx_buf[RX_SIZE];
static volatile uint8_t rx_head, rx_tail;
static volatile bool rx_lost;
static volatile uint8_t tx_buf[TX_SIZE];
static volatile uint8_t tx_head, tx_tail;
static uint8_t rx_window[5];          // the five bytes received before the latest one
static volatile uint8_t rx_mark_idx;  // ring index of the byte that ended an ESTOP ...
static volatile bool rx_mark;         // ... while the main loop has not read it yet

// R-ESTOP-ISR: an ESTOP frame (LEN 6, any SEQ, TYPE 0x04, CRC, SYNC) switches every output off
// from this interrupt, the moment its last byte is in, whatever the main loop is doing; the
// board's decoder then handles the frame as any other (latch, ACK, FAULT). The CRC is
// computed only for a byte sequence that already looks like one (rare), in about 100 cycles.
static bool ends_estop(uint8_t byte) {
    if (byte != proto::SYNC || rx_window[0] != 6 || rx_window[2] != proto::ESTOP) return false;
    uint16_t crc = 0xFFFF;
    for (uint8_t i = 0; i < 3; ++i) crc = _crc_ccitt_update(crc, rx_window[i]);
    return crc == (uint16_t)(rx_window[3] | (uint16_t)rx_window[4] << 8);
}

#if CABLECTL_MEGA
#define CABLECTL_RX_vect USART0_RX_vect
#define CABLECTL_UDRE_vect USART0_UDRE_vect
#else
#define CABLECTL_RX_vect USART_RX_vect
#define CABLECTL_UDRE_vect USART_UDRE_vect
#endif

ISR(CABLECTL_RX_vect) {
    const uint8_t status = UCSR0A;
    const uint8_t byte = UDR0;
    if (status & _BV(DOR0)) rx_lost = true;  // the UART overran before this byte
    const bool estop = ends_estop(byte);
    for (uint8_t i = 0; i < 4; ++i) rx_window[i] = rx_window[i + 1];
    rx_window[4] = byte;
    if (estop) {
        pwm_off_all();  // every pin to its PORT value, 0, now
        estop_cut = true;
    }
    const uint8_t next = (uint8_t)((rx_head + 1) & (RX_SIZE - 1));
    if (next == rx_tail) {
        rx_lost = true;
        if (estop && rx_head != rx_tail) {  // mark the last byte kept: the board decides then
            rx_mark_idx = (uint8_t)((rx_head - 1) & (RX_SIZE - 1));
            rx_mark = true;
        }
        return;
    }
    if (estop) {
        rx_mark_idx = rx_head;
        rx_mark = true;
    }
    rx_buf[rx_head] = byte;
    rx_head = next;
}

ISR(CABLECTL_UDRE_vect) {
    const uint8_t tail = tx_tail;
    if (tail == tx_head) {
        UCSR0B &= (uint8_t)~_BV(UDRIE0);
        return;
    }
    UDR0 = tx_buf[tail];
    tx_tail = (uint8_t)((tail + 1) & (TX_SIZE - 1));
}

bool hal_rx_read(uint8_t* byte, bool* estop_cut_here) {
    const uint8_t tail = rx_tail;
    *estop_cut_here = false;
    if (tail == rx_head) return false;
    if (rx_mark && rx_mark_idx == tail) {
        rx_mark = false;
        *estop_cut_here = true;
        pwm::forced_off(micros());  // the sequencer learns now what the interrupt did
    }
    *byte = rx_buf[tail];
    rx_tail = (uint8_t)((tail + 1) & (RX_SIZE - 1));
    return true;
}

bool hal_rx_take_overflow() {
    if (!rx_lost) return false;
    rx_lost = false;
    return true;
}

uint8_t hal_tx_room() { return (uint8_t)((tx_tail - tx_head - 1) & (TX_SIZE - 1)); }

void hal_tx_write(const uint8_t* data, uint8_t len) {
    for (uint8_t i = 0; i < len; ++i) {
        const uint8_t next = (uint8_t)((tx_head + 1) & (TX_SIZE - 1));
        while (next == tx_tail) {
        }  // the UDRE interrupt drains one byte every 40 us
        tx_buf[tx_head] = data[i];
        tx_head = next;
        UCSR0B |= _BV(UDRIE0);
    }
}

// ---------------------------------------------------------------- watchdog

// The watchdog runs in interrupt-and-reset mode with a 250 ms time-out: if the main loop
// stops feeding it, this interrupt zeroes the PWM at 250 ms and leaves the marker for
// hal_reset_cause(); running the vector switched the watchdog to reset mode, and the next
// time-out resets the MCU 500 ms after the last feed. If interrupts are blocked the vector
// cannot run and the hardware resets at that same second time-out.
ISR(WDT_vect) {
    pwm_off_all();
    wdt_fired_marker = WDT_FIRED_MAGIC;
    for (;;) {
    }
}

void hal_feed_watchdog() {
    wdt_reset();
    WDTCSR |= _BV(WDIE);  // setting WDIE needs no timed sequence
}

// ---------------------------------------------------------------- idle

// Timer1 and Timer2 overflow interrupts do nothing but wake the main loop: with the three
// timers a third of a period apart (hal_init), some overflow comes every 341 us.
EMPTY_INTERRUPT(TIMER1_OVF_vect);
EMPTY_INTERRUPT(TIMER2_OVF_vect);

void hal_idle(uint32_t quiet_us) {
    // Sleep (idle mode: timers, PWM, USART and ADC run on) until a received byte, a finished
    // acquisition or 400 us before the board's next deadline; the timer overflows (every
    // 341 us) and every other interrupt wake the CPU to check, cheaply, without a full pass of
    // the board logic. The check and the sleep are atomic: SEI lets the next instruction
    // (SLEEP) run before a pending interrupt.
    if (quiet_us <= 400 || pwm::pending()) return;
    const uint32_t start = micros();
    const uint32_t span = quiet_us - 400;
    for (;;) {
        cli();
        if (rx_head != rx_tail || adc_done || micros() - start >= span) break;
        SMCR = _BV(SE);  // SM2..0 = 0: idle
        sei();
        __asm__ __volatile__("sleep");
        SMCR = 0;
    }
    sei();
}

// ---------------------------------------------------------------- init

#if CABLECTL_MEGA
void hal_init() {
    // Outputs low before they become outputs: PWM pins (PE3-5, PH3-6, PB4-6, PL3-4) and the
    // direction pins (PA0-7, PC4-7).
    PORTE &= (uint8_t) ~(_BV(PE3) | _BV(PE4) | _BV(PE5));
    PORTH &= (uint8_t) ~(_BV(PH3) | _BV(PH4) | _BV(PH5) | _BV(PH6));
    PORTB &= (uint8_t) ~(_BV(PB4) | _BV(PB5) | _BV(PB6));
    PORTL &= (uint8_t) ~(_BV(PL3) | _BV(PL4));
    PORTA = 0;
    PORTC &= 0x0F;
    DDRE |= _BV(PE3) | _BV(PE4) | _BV(PE5);
    DDRH |= _BV(PH3) | _BV(PH4) | _BV(PH5) | _BV(PH6);
    DDRB |= _BV(PB4) | _BV(PB5) | _BV(PB6);
    DDRL |= _BV(PL3) | _BV(PL4);
    DDRA = 0xFF;
    DDRC |= 0xF0;
    pwm_off_all();

    // Timers 1, 3, 4, 5: fast PWM 8-bit (WGM 5), /64. Timer2: fast PWM (WGM 3), /64. Timer0
    // untouched (the core's millis()/micros()).
    TCCR1A = _BV(WGM10);
    TCCR1B = _BV(WGM12) | _BV(CS11) | _BV(CS10);
    TCCR3A = _BV(WGM30);
    TCCR3B = _BV(WGM32) | _BV(CS31) | _BV(CS30);
    TCCR4A = _BV(WGM40);
    TCCR4B = _BV(WGM42) | _BV(CS41) | _BV(CS40);
    TCCR5A = _BV(WGM50);
    TCCR5B = _BV(WGM52) | _BV(CS51) | _BV(CS50);
    TCCR2A = _BV(WGM21) | _BV(WGM20);
    TCCR2B = _BV(CS22);
    // As on the Uno: Timer1 and Timer2 a third of a period apart from Timer0, so their
    // overflow interrupts and Timer0's wake an idle loop every 341 us.
    {
        const uint8_t sreg = SREG;
        cli();
        const uint8_t t0 = TCNT0;
        TCNT1 = (uint8_t)(t0 + 85 + 1);
        TCNT2 = (uint8_t)(t0 + 171 + 1);
        SREG = sreg;
    }
    TIMSK1 = _BV(TOIE1);
    TIMSK2 = _BV(TOIE2);

    // ADC: as on the Uno; the digital buffers of A0..A11 (ADC0..7 in DIDR0, ADC8..11 in DIDR2)
    // off.
    DIDR0 = 0xFF;
    DIDR2 = 0x0F;
    ADCSRB = 0;
    ADMUX = ADMUX_AVCC;
    ADCSRA = ADCSRA_BASE | ADPS_125K;

    // USART0: 250000 baud 8N1, UBRR0 = 3 (exact at 16 MHz), as on the Uno.
    UCSR0A = 0;
    UBRR0 = 3;
    UCSR0C = _BV(UCSZ01) | _BV(UCSZ00);
    UCSR0B = _BV(RXEN0) | _BV(TXEN0) | _BV(RXCIE0);

    wdt_enable(WDTO_250MS);
    hal_feed_watchdog();
}
#else
void hal_init() {
    // Outputs low before they become outputs: PWM and direction pins.
    PORTD &= (uint8_t) ~(_BV(PD2) | _BV(PD3) | _BV(PD4) | _BV(PD5) | _BV(PD6) | _BV(PD7));
    PORTB &= (uint8_t) ~(_BV(PB0) | _BV(PB1) | _BV(PB2) | _BV(PB3) | _BV(PB4) | _BV(PB5));
    DDRD |= _BV(PD2) | _BV(PD3) | _BV(PD4) | _BV(PD5) | _BV(PD6) | _BV(PD7);
    DDRB |= _BV(PB0) | _BV(PB1) | _BV(PB2) | _BV(PB3) | _BV(PB4) | _BV(PB5);
    pwm_off_all();

    // Timer1: fast PWM 8-bit (WGM 5), /64. Timer2: fast PWM (WGM 3), /64. Timer0 untouched.
    TCCR1A = _BV(WGM10);
    TCCR1B = _BV(WGM12) | _BV(CS11) | _BV(CS10);
    TCCR2A = _BV(WGM21) | _BV(WGM20);
    TCCR2B = _BV(CS22);
    // A third of a period apart from Timer0 (the 4-tick offset: the instructions in between),
    // so the three overflow interrupts wake an idle loop every 341 us.
    {
        const uint8_t sreg = SREG;
        cli();
        const uint8_t t0 = TCNT0;
        TCNT1 = (uint8_t)(t0 + 85 + 1);
        TCNT2 = (uint8_t)(t0 + 171 + 1);
        SREG = sreg;
    }
    TIMSK1 = _BV(TOIE1);
    TIMSK2 = _BV(TOIE2);

    // ADC: AVcc reference, 125 kHz ADC clock (/128: about 104 us per conversion), interrupt
    // on completion; the SoftPot inputs' digital buffers off.
    DIDR0 = 0x3F;
    ADMUX = ADMUX_AVCC;
    ADCSRA = ADCSRA_BASE | ADPS_125K;

    // USART0: 250000 baud, 8N1, normal speed: UBRR = 16e6 / (16 * 250000) - 1 = 3, exact. No
    // U2X: it is not needed for an exact rate here, and without it the receiver takes 16
    // samples a bit instead of 8 (datasheet 20.8: more tolerance of noise and rate error).
    // UCSR0A first: the chip does not care, but simavr derives its byte time from UBRR's write.
    UCSR0A = 0;
    UBRR0 = 3;
    UCSR0C = _BV(UCSZ01) | _BV(UCSZ00);
    UCSR0B = _BV(RXEN0) | _BV(TXEN0) | _BV(RXCIE0);

    wdt_enable(WDTO_250MS);
    hal_feed_watchdog();
}
#endif

#endif  // __AVR__
