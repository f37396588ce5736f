// hal.h on the Arduino Uno (ATmega328P, 16 MHz): PWM and direction pins, interrupt-driven
// ADC acquisition, a direct USART driver, the hardware watchdog and the reset cause.
//
// Pin map (also in cablectl.ino and firmware/README.md):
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
// Why not HardwareSerial: it drops bytes silently when its RX buffer is full and never
// reports a UART overrun, but FAULT RX_OVERFLOW must be reported; and its write() blocks
// when the TX buffer is full, whereas telemetry must be dropped instead. The driver below
// counts both kinds of loss and lets the caller check the free TX space first.
#if defined(__AVR__)

#include <avr/interrupt.h>
#include <avr/io.h>
#include <avr/wdt.h>

#include "hal.h"
#include "hal_avr.h"

// ---------------------------------------------------------------- reset cause

// Both live in .noinit: the C runtime must not clear them between the reset and setup().
static uint8_t mcusr_at_boot __attribute__((section(".noinit")));
static uint32_t wdt_fired_marker __attribute__((section(".noinit")));
static const uint32_t WDT_FIRED_MAGIC = 0x57445446UL;  // "WDTF"

// Runs from .init3, before .data/.bss are set up: save MCUSR, clear it (a set WDRF keeps the
// watchdog enabled) and stop a watchdog still running from before the reset.
void hal_capture_mcusr() __attribute__((naked, used, section(".init3")));
void hal_capture_mcusr() {
    mcusr_at_boot = MCUSR;
    MCUSR = 0;
    wdt_disable();
}

uint8_t hal_reset_cause() {
    // Without a bootloader MCUSR tells the cause. The Uno's stock Optiboot (4.4) reads and
    // clears MCUSR before starting the sketch, so after a watchdog reset MCUSR reads 0; the
    // marker that the watchdog interrupt leaves in .noinit RAM tells it in that case.
    uint8_t cause = (uint8_t)(mcusr_at_boot & 0x0F);
    if (wdt_fired_marker == WDT_FIRED_MAGIC) cause |= 0x08;  // WDRF
    wdt_fired_marker = 0;
    return cause;
}

// ---------------------------------------------------------------- outputs

static void pwm_off_all() {
    TCCR0A &= (uint8_t) ~(_BV(COM0A1) | _BV(COM0B1));
    TCCR1A &= (uint8_t) ~(_BV(COM1A1) | _BV(COM1B1));
    TCCR2A &= (uint8_t) ~(_BV(COM2A1) | _BV(COM2B1));
}

// Compare value v on channel ch; 0 disconnects the timer from the pin (its PORT bit is 0),
// because fast PWM with a compare value of 0 still emits a one-tick spike every period.
static void write_pwm(uint8_t ch, uint8_t v) {
    switch (ch) {
        case 0:
            OCR2B = v;
            if (v) TCCR2A |= _BV(COM2B1); else TCCR2A &= (uint8_t)~_BV(COM2B1);
            break;
        case 1:
            OCR0B = v;
            if (v) TCCR0A |= _BV(COM0B1); else TCCR0A &= (uint8_t)~_BV(COM0B1);
            break;
        case 2:
            OCR0A = v;
            if (v) TCCR0A |= _BV(COM0A1); else TCCR0A &= (uint8_t)~_BV(COM0A1);
            break;
        case 3:
            OCR1A = v;
            if (v) TCCR1A |= _BV(COM1A1); else TCCR1A &= (uint8_t)~_BV(COM1A1);
            break;
        case 4:
            OCR1B = v;
            if (v) TCCR1A |= _BV(COM1B1); else TCCR1A &= (uint8_t)~_BV(COM1B1);
            break;
        case 5:
            OCR2A = v;
            if (v) TCCR2A |= _BV(COM2A1); else TCCR2A &= (uint8_t)~_BV(COM2A1);
            break;
        default:
            break;
    }
}

static void write_dir(uint8_t ch, bool positive) {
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

static int8_t dir_sign[6];  // last direction written: +1, -1, or 0 before the first

void hal_set_output(uint8_t ch, int16_t duty_permille) {
    if (ch >= 6) return;
    if (duty_permille == 0) {
        write_pwm(ch, 0);
        return;
    }
    const bool positive = duty_permille > 0;
    uint16_t mag = (uint16_t)(positive ? duty_permille : -duty_permille);
    if (mag > 1000) mag = 1000;
    const uint8_t v = (uint8_t)((mag * 51u) / 200u);  // = mag * 255 / 1000, in 16 bits
    const int8_t sign = positive ? 1 : -1;
    if (sign != dir_sign[ch]) {
        write_pwm(ch, 0);  // never drive the new direction with the old duty, even briefly
        write_dir(ch, positive);
        dir_sign[ch] = sign;
    }
    write_pwm(ch, v);
}

// ---------------------------------------------------------------- ADC

static volatile uint16_t adc_sum[6];
static volatile uint8_t adc_ch;
static volatile uint8_t adc_rounds_left;
static volatile bool adc_done;

static const uint8_t ADMUX_AVCC = _BV(REFS0);  // AVcc reference, right-adjusted result

void hal_adc_start(uint8_t oversample) {
    for (uint8_t ch = 0; ch < 6; ++ch) adc_sum[ch] = 0;
    adc_ch = 0;
    adc_rounds_left = oversample ? oversample : 1;
    adc_done = false;
    ADMUX = ADMUX_AVCC | 0;
    ADCSRA |= _BV(ADSC);
}

ISR(ADC_vect) {
    const uint8_t ch = adc_ch;
    adc_sum[ch] += ADC;
    uint8_t next = (uint8_t)(ch + 1);
    if (next == 6) {
        next = 0;
        if (--adc_rounds_left == 0) {
            adc_done = true;
            return;
        }
    }
    adc_ch = next;
    ADMUX = ADMUX_AVCC | next;  // no conversion is running: safe to switch the input now
    ADCSRA |= _BV(ADSC);
}

bool hal_adc_poll(uint16_t sums[6]) {
    if (!adc_done) return false;
    for (uint8_t ch = 0; ch < 6; ++ch) sums[ch] = adc_sum[ch];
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

ISR(USART_RX_vect) {
    const uint8_t status = UCSR0A;
    const uint8_t byte = UDR0;
    if (status & _BV(DOR0)) rx_lost = true;  // the UART overran before this byte
    const uint8_t next = (uint8_t)((rx_head + 1) & (RX_SIZE - 1));
    if (next == rx_tail) {
        rx_lost = true;
        return;
    }
    rx_buf[rx_head] = byte;
    rx_head = next;
}

ISR(USART_UDRE_vect) {
    const uint8_t tail = tx_tail;
    if (tail == tx_head) {
        UCSR0B &= (uint8_t)~_BV(UDRIE0);
        return;
    }
    UDR0 = tx_buf[tail];
    tx_tail = (uint8_t)((tail + 1) & (TX_SIZE - 1));
}

bool hal_rx_read(uint8_t* byte) {
    const uint8_t tail = rx_tail;
    if (tail == rx_head) return false;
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

// ---------------------------------------------------------------- init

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

    // ADC: AVcc reference, 125 kHz ADC clock (/128: about 104 us per conversion), interrupt
    // on completion; the SoftPot inputs' digital buffers off.
    DIDR0 = 0x3F;
    ADMUX = ADMUX_AVCC;
    ADCSRA = _BV(ADEN) | _BV(ADIE) | _BV(ADPS2) | _BV(ADPS1) | _BV(ADPS0);

    // USART0: 250000 baud with U2X (UBRR = 16e6 / (8 * 250000) - 1 = 7, exact), 8N1.
    UBRR0 = 7;
    UCSR0A = _BV(U2X0);
    UCSR0C = _BV(UCSZ01) | _BV(UCSZ00);
    UCSR0B = _BV(RXEN0) | _BV(TXEN0) | _BV(RXCIE0);

    wdt_enable(WDTO_250MS);
    hal_feed_watchdog();
}

#endif  // __AVR__
