/* Runs the real cablectl ELF in simavr (ATmega328P, 6 channels, or ATmega2560, 12 channels:
 * from the ELF's e_flags, avr5 or avr6, or SIMRUN_MCU; 16 MHz) behind a line protocol on
 * stdin/stdout: tests/firmware/test_firmware_simavr.py and the emulator's firmware backend
 * (cablectl.emulator.simavr) drive it. Lockstep (the default): simulated time advances only
 * inside `run`/`step`, so results do not depend on the host's speed. Real time (`rt 1`, the
 * library build's emulator with a wall clock): a thread of its own runs the MCU paced against
 * CLOCK_MONOTONIC and the host exchanges with it through `poll`/`inputs`/`rx` (see "real-time
 * mode" below). Time is counted across resets (simavr restarts its cycle counter at every
 * reset). Commands are serialised with the pacing thread by the MCU's lock, but for the
 * real-time exchanges (`poll`, `rx`, `inputs`), which go through a mailbox.
 *
 *   run <us>               simulate; {"t_us": now, "tx": hex, "tx_us": [per-byte times],
 *                          "resets": n, "outs": [[t_us, ch, duty], ...] (with `outlog 1`)}
 *   step <us> [<c0..c5> <sigma>]  simulate (after setting the inputs as `adcc` does); one
 *                          line "S <t_us> <tx hex|-> <d0..d5> <resets> <hanging>"
 *                          with the duty (per mille, signed) each channel's pins drive at the
 *                          end, then (with `outlog 1`) lines "O <t_us> <ch> <duty>" for every
 *                          change of a channel's pins during the step, in order
 *   rx <hex>               queue bytes for the board's RX pin (fed at the UART's byte rate)
 *   adc <mV0> ... <mV5>    voltages on A0..A5 (AVcc = 5000 mV), no noise
 *   adcc <c0> .. <c5> <sigma>   inputs in ADC counts (real numbers): each conversion reads
 *                          floor(c + N(0, sigma)), clamped to 0..1023 (seed: `seed`)
 *   seed <n>               seed of the conversion noise
 *   hiz <mask>             channels whose source is high-impedance (a lifted wiper held only
 *                          by its pull-down): the first conversion after the multiplexer
 *                          switched to such a channel reads the sample-and-hold's charge, i.e.
 *                          the previous conversion's value
 *   regs                   {"PORTB": n, ...} selected I/O registers
 *   jump <byte address>    set the PC there with interrupts enabled (a hung main loop)
 *   hang <us> <spin byte address> [<at byte address>]  stall the main loop for us (interrupts
 *                          keep running): the PC parks on the spin loop and comes back where it
 *                          was; with `at`, the stall starts when the PC gets there (e.g. loop())
 *   cli                    clear the I flag (with `jump`: a hang with interrupts blocked)
 *   reset <mcusr>          reset the MCU now with these MCUSR flags (power-on 1, external 2)
 *   boot <none|optiboot44|optiboot6|optiboot8|stk500v2>  what a bootloader does to MCUSR and R2 after
 *                          every reset (the application then starts at once, no delay):
 *                          optiboot44 (4.4, the stock Uno's) clears MCUSR, R2 untouched;
 *                          optiboot6 (4.6 to 6.x) clears MCUSR and hands the flags over in
 *                          R2; optiboot8 (7.x, 8) keeps MCUSR and also sets R2. After an
 *                          external reset each runs and leaves through its own watchdog
 *                          reset: optiboot6 then hands over WDRF alone, optiboot8 EXTRF|WDRF
 *                          in R2 with MCUSR = EXTRF (it clears the WDRF it caused);
 *                          stk500v2 (the Mega 2560's) clears MCUSR, hands nothing over and
 *                          (worst case) leaves 0x0D in R2; it never exits by watchdog
 *   outlog <0|1>           report pin changes in `step`
 *   sleepstat              {"sleep_cycles": n, "cycles": n}
 *   adclog                 {"acq_starts": [cycle, ...], "acq_micros": [us, ...], "conv":
 *                          [[cycle, ch], ...]} since the last call: the start of every
 *                          acquisition (a conversion of A0 after one of another input), also
 *                          as the sketch's micros() then (with `microsaddr`), and of every
 *                          conversion (ch -1: not A0..A5); cycles (16 per us) across resets;
 *                          at most 4096 of each
 *   rxlog                  {"rx_us": [us, ...]}: since the last call, when the UART receive
 *                          interrupt was entered (a byte complete), at most 4096
 *   microsaddr <addr>      data address of the core's timer0_overflow_count (for adclog)
 *   clock <main byte address> <overflows>  the board's clock offset: at every sketch start,
 *                          when the PC first reaches main() (the C runtime has cleared .bss,
 *                          the core's init() has not started Timer0 yet), timer0_overflow_count
 *                          (`microsaddr`) is set to <overflows>, so that the sketch's micros()
 *                          starts at 1024 us per overflow instead of 0 (a board whose clock was
 *                          not reset with the others'); 0 overflows: none
 *   inputs <c0..c5> <sigma> <r0..r5>  as `adcc`, and each input then moves at r counts per us
 *                          from now on (for at most 20 ms): each conversion reads its own time
 *   rt 1 <lag_us> <notify_us> [<priority> [<ppm>]] | rt 0   run the MCU in real time by itself
 *                          (run/step refused meanwhile; pin changes are logged), or stop it
 *                          where it is; priority of the pacing thread: 0 as the process's,
 *                          1 (default) nice -5, 2 SCHED_FIFO 10 (each where allowed, else the
 *                          next lower); ppm: the board's clock rate error, its crystal's (the
 *                          MCU runs 16 (1 + ppm 1e-6) cycles per wall-clock us; default 0);
 *                          `rx` and `inputs` then go through a mailbox
 *   rtclock                {"anchor_ns", "anchor_cycle", "slipped_cycles", "rate"}: real time,
 *                          the board's cycle at CLOCK_MONOTONIC ns is anchor_cycle + (ns -
 *                          anchor_ns) 16e-3 rate - slipped_cycles (where the pacing keeps it)
 *   xhold <us>             (tests) hold the real-time mailbox for us, as a host thread that
 *                          was preempted while it held it: the board must run on meanwhile
 *   poll                   what the real-time board did since the last poll: the `step` reply
 *                          (S and O lines), then "R <lag> <peak lag> <slipped> <slips> <busy>
 *                          <wall> <nice> <window peak lag> <fifo> <late wake> <slice max>
 *                          <yielded>" (us; busy: wall time spent
 *                          simulating, since `rt 1`; peak lag: the most the board was behind
 *                          the wall clock since `rt 1`, window peak lag: since the last poll;
 *                          nice and SCHED_FIFO priority (0: none) of the pacing thread;
 *                          late wake: the most the OS ran it late after a sleep; slice max:
 *                          the longest a slice took (slow, or the thread preempted in it);
 *                          yielded: wall time it let other commands have the MCU, since `rt 1`)
 *
 *   info                   {"mcu": name, "channels": n}; with 12 channels every <c0..c5>,
 *                          <d0..d5>, <mV0..mV5> and <r0..r5> above holds 12 values
 *
 * Every reply ends with a line "ok" (or "err <reason>").
 */
#define _GNU_SOURCE /* gettid */
#include <errno.h>
#include <math.h>
#include <pthread.h>
#include <stdarg.h>
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <sys/eventfd.h>
#include <sys/resource.h>
#include <time.h>
#include <unistd.h>

#include "avr_adc.h"
#include "avr_extint.h"
#include "avr_uart.h"
#include "sim_avr.h"
#include "sim_elf.h"

#define F_CPU 16000000u
#define CYCLES_PER_US (F_CPU / 1000000u)
#define QUEUE 65536
#define MAX_OUTLOG 4096

static avr_t *avr;

/* Replies are collected here: main() prints them; the library build returns them. */
static __thread char *obuf; /* per thread: the pacing thread's messages stay its own */
static __thread size_t olen, ocap;

static void outf(const char *fmt, ...) {
    for (;;) {
        va_list ap;
        va_start(ap, fmt);
        int n = vsnprintf(obuf ? obuf + olen : NULL, obuf ? ocap - olen : 0, fmt, ap);
        va_end(ap);
        if (n < 0) return;
        if (obuf && olen + (size_t)n < ocap) {
            olen += (size_t)n;
            return;
        }
        size_t need = olen + (size_t)n + 1;
        ocap = ocap * 2 > need ? ocap * 2 : need + 4096;
        char *grown = realloc(obuf, ocap);
        if (!grown) abort();
        obuf = grown;
    }
}
static avr_irq_t *uart_in;
#define MAXCH 12
static int nch = 6; /* the board's channels: 6 (atmega328p) or 12 (atmega2560) */
static const char *mcu_name = "atmega328p";
static avr_irq_t *adc_in[MAXCH];

static uint8_t rx_q[QUEUE];
static size_t rx_head, rx_tail;
static int rx_xoff;

static uint8_t tx_buf[QUEUE];
static uint64_t tx_cycle[QUEUE];
static size_t tx_len;

/* time across resets */
static uint64_t cycle_base;
static uint64_t last_cycle;
static unsigned resets;
static int reset_seen;
static uint64_t sleep_cycles;

/* ADC inputs */
static double adc_counts[MAXCH];
static double adc_sigma;
static double adc_rate[MAXCH];         /* counts per us, from adc_ref_cycle on (rt mode) */
static uint64_t adc_ref_cycle;
#define ADC_EXTRAPOLATE_MAX_US 20000 /* no further: a host that stopped polling */
static int adc_use_counts;
static unsigned adc_mv[MAXCH];
static uint16_t hiz_mask;
static int last_mux = -1;
static unsigned last_value_mv = 0;
static uint64_t rng_state = 0x9E3779B97F4A7C15ull;
#define MAX_ADCLOG 4096
static uint64_t acq_start_log[MAX_ADCLOG];
static uint32_t acq_micros_log[MAX_ADCLOG];
static unsigned micros_addr;
static size_t acq_start_len;
static struct {
    uint64_t cycle;
    int ch;
} conv_log[MAX_ADCLOG];
static size_t conv_len;
static int prev_conv_ch = -2;
static uint32_t rx_vector_pc = 0x48; /* USART_RX: vector 18 (328P), 25 (2560), byte address */
static uint64_t rx_isr_log[MAX_ADCLOG];
static size_t rx_isr_len;

/* bootloader emulation */
enum { BOOT_NONE, BOOT_OPTI44, BOOT_OPTI6, BOOT_OPTI8, BOOT_STK500V2 };
static int boot_mode = BOOT_NONE;

/* main-loop stall */
static int hanging;
static uint64_t hang_until;
static uint32_t hang_saved_pc;
static uint32_t hang_spin_pc;

/* the board clock's offset (`clock`): timer0_overflow_count at main() */
static uint32_t clock_main_pc;
static uint32_t clock_overflows;
static int clock_pending; /* at this sketch start, main() not reached yet */

/* outputs */
static int outlog;
static int16_t out_duty[MAXCH];
static struct {
    uint64_t t_us;
    uint8_t ch;
    int16_t duty;
} outlog_buf[MAX_OUTLOG];
static size_t outlog_len;

static uint64_t now_cycles(void) { return cycle_base + avr->cycle; }

static avr_uart_t *uart0;

/* simavr's byte time counts a parity bit even without parity (11 bits): make 8N1 10 bits, as
 * on the wire (250000 baud: 40 us per byte). It recomputes the time when UBRR is written. */
static void fix_uart_timing(void) {
    if (uart0 && uart0->cycles_per_byte % 11 == 0) {
        uart0->cycles_per_byte = uart0->cycles_per_byte / 11 * 10;
    }
}

/* The watchdog in interrupt-and-reset mode: on the chip a time-out clears WDIE at once
 * (datasheet: the next time-out resets), whether or not the vector can run; simavr clears
 * it only when the vector runs, so with interrupts blocked it would never reset. */
static void fix_watchdog(void) {
    uint8_t wdtcsr = avr->data[0x60];
    if ((wdtcsr & 0x80) && (wdtcsr & 0x40) && (wdtcsr & 0x08) && !avr->sreg[S_I]) {
        avr->data[0x60] = (uint8_t)(wdtcsr & ~0x40);
    }
}

static uint64_t rng_next(void) {
    /* xorshift64*: deterministic per seed */
    rng_state ^= rng_state >> 12;
    rng_state ^= rng_state << 25;
    rng_state ^= rng_state >> 27;
    return rng_state * 2685821657736338717ull;
}

static double rng_gauss(void) {
    double u1 = ((double)(rng_next() >> 11) + 1.0) / 9007199254740993.0;
    double u2 = (double)(rng_next() >> 11) / 9007199254740992.0;
    return sqrt(-2.0 * log(u1)) * cos(6.283185307179586 * u2);
}

static void feed(void) {
    while (!rx_xoff && rx_tail != rx_head) {
        uint8_t b = rx_q[rx_tail];
        rx_tail = (rx_tail + 1) % QUEUE;
        avr_raise_irq(uart_in, b);
    }
}

static void on_tx(struct avr_irq_t *irq, uint32_t value, void *param) {
    (void)irq;
    (void)param;
    if (tx_len < QUEUE) {
        tx_buf[tx_len] = (uint8_t)value;
        tx_cycle[tx_len] = now_cycles();
        ++tx_len;
    }
}

static void on_xon(struct avr_irq_t *irq, uint32_t value, void *param) {
    (void)irq;
    (void)value;
    (void)param;
    rx_xoff = 0;
    feed();
}

static void on_xoff(struct avr_irq_t *irq, uint32_t value, void *param) {
    (void)irq;
    (void)value;
    (void)param;
    rx_xoff = 1;
}

/* What the Arduino core's micros() would return now: TCNT0 read the way an IN instruction
 * reads it (simavr updates the register only in its read callback), the overflow count from
 * RAM, a pending overflow counted. 0 without `microsaddr`. */
static uint32_t sketch_micros(void) {
    if (!micros_addr) return 0;
    const uint16_t tcnt0 = 0x46, tifr0 = 0x35;
    uint8_t t = avr->data[tcnt0];
    if (avr->io[AVR_DATA_TO_IO(tcnt0)].r.c) {
        t = avr->io[AVR_DATA_TO_IO(tcnt0)].r.c(avr, tcnt0, avr->io[AVR_DATA_TO_IO(tcnt0)].r.param);
    }
    uint32_t m = (uint32_t)avr->data[micros_addr] | (uint32_t)avr->data[micros_addr + 1] << 8 |
                 (uint32_t)avr->data[micros_addr + 2] << 16 |
                 (uint32_t)avr->data[micros_addr + 3] << 24;
    if ((avr->data[tifr0] & 1) && t < 255) ++m;
    return ((m << 8) + t) * 4u;
}

/* A conversion starts: put the voltage of the selected input on it. */
static void on_adc_trigger(struct avr_irq_t *irq, uint32_t value, void *param) {
    (void)irq;
    (void)param;
    union {
        avr_adc_mux_t mux;
        uint32_t v;
    } e = {.v = value};
    int ch = (int)e.mux.src;
    int slot = ch; /* the adc_in[] simavr reads for this conversion */
    if (nch > 8 && e.mux.kind == ADC_MUX_SINGLE && (avr->data[0x7B] & 0x08) /* MUX5 */) {
        ch = 8 + (avr->data[0x7C] & 7); /* ADC8..15: simavr keeps 8 values, see simrun_open */
    }
    int logged = (e.mux.kind == ADC_MUX_SINGLE && ch >= 0 && ch < nch) ? ch : -1;
    if (conv_len < MAX_ADCLOG) {
        conv_log[conv_len].cycle = now_cycles();
        conv_log[conv_len].ch = logged;
        ++conv_len;
    }
    if (logged == 0 && prev_conv_ch != 0 && acq_start_len < MAX_ADCLOG) {
        acq_micros_log[acq_start_len] = sketch_micros();
        acq_start_log[acq_start_len++] = now_cycles();
    }
    prev_conv_ch = logged;
    if (logged < 0) return;
    unsigned mv;
    if (adc_use_counts) {
        double c = adc_counts[ch] + (adc_sigma > 0 ? adc_sigma * rng_gauss() : 0.0);
        if (adc_rate[ch] != 0.0) {
            double dt = (double)(now_cycles() - adc_ref_cycle) / CYCLES_PER_US;
            c += adc_rate[ch] * (dt < ADC_EXTRAPOLATE_MAX_US ? dt : ADC_EXTRAPOLATE_MAX_US);
        }
        double counts = floor(c);
        if (counts < 0) counts = 0;
        if (counts > 1023) counts = 1023;
        /* the middle of that count's voltage band: simavr computes mV x 1023 / 5000 */
        mv = (unsigned)ceil((counts + 0.5) * 5000.0 / 1023.0);
        if (counts >= 1023) mv = 5000;
        if (counts <= 0) mv = 0;
    } else {
        mv = adc_mv[ch];
    }
    if ((hiz_mask >> ch & 1) && ch != last_mux && last_mux >= 0) {
        mv = last_value_mv;  /* the sample-and-hold still holds the previous channel */
    }
    last_mux = ch;
    last_value_mv = mv;
    avr_raise_irq(adc_in[slot], mv);
}

static void no_sleep(avr_t *a, avr_cycle_count_t how_long) {
    (void)a;
    sleep_cycles += how_long + 1;
}

static int hexval(char c) {
    if (c >= '0' && c <= '9') return c - '0';
    if (c >= 'a' && c <= 'f') return c - 'a' + 10;
    if (c >= 'A' && c <= 'F') return c - 'A' + 10;
    return -1;
}

enum {
    R_PINB = 0x23, R_DDRB = 0x24, R_PORTB = 0x25, R_PIND = 0x29, R_DDRD = 0x2A, R_PORTD = 0x2B,
    R_TCCR0A = 0x44, R_OCR0A = 0x47, R_OCR0B = 0x48, R_MCUSR = 0x54, R_TCCR1A = 0x80,
    R_OCR1AL = 0x88, R_OCR1BL = 0x8A, R_TCCR2A = 0xB0, R_OCR2A = 0xB3, R_OCR2B = 0xB4,
};

typedef struct {
    const char *name;
    uint16_t addr;
} reg_t;
static const reg_t REGS_328P[] = {
    {"PORTB", 0x25},  {"DDRB", 0x24},   {"PORTD", 0x2B},  {"DDRD", 0x2A},  {"TCCR0A", 0x44},
    {"TCCR0B", 0x45}, {"OCR0A", 0x47},  {"OCR0B", 0x48},  {"TCCR1A", 0x80}, {"TCCR1B", 0x81},
    {"OCR1AL", 0x88}, {"OCR1BL", 0x8A}, {"TCCR2A", 0xB0}, {"TCCR2B", 0xB1}, {"OCR2A", 0xB3},
    {"OCR2B", 0xB4},  {"MCUSR", 0x54},  {"WDTCSR", 0x60}, {"UCSR0A", 0xC0}, {"UCSR0B", 0xC1},
    {"UBRR0L", 0xC4}, {"ADCSRA", 0x7A}, {"ADMUX", 0x7C},  {"DIDR0", 0x7E},  {"SMCR", 0x53},
    {NULL, 0},
};
static const reg_t REGS_2560[] = {
    {"PORTA", 0x22},  {"DDRA", 0x21},   {"PORTB", 0x25},  {"DDRB", 0x24},   {"PORTC", 0x28},
    {"DDRC", 0x27},   {"PORTE", 0x2E},  {"DDRE", 0x2D},   {"PORTH", 0x102}, {"DDRH", 0x101},
    {"PORTL", 0x10B}, {"DDRL", 0x10A},  {"TCCR0A", 0x44}, {"TCCR0B", 0x45}, {"TCCR1A", 0x80},
    {"TCCR1B", 0x81}, {"TCCR2A", 0xB0}, {"TCCR2B", 0xB1}, {"TCCR3A", 0x90}, {"TCCR3B", 0x91},
    {"TCCR4A", 0xA0}, {"TCCR4B", 0xA1}, {"TCCR5A", 0x120}, {"TCCR5B", 0x121}, {"MCUSR", 0x54},
    {"WDTCSR", 0x60}, {"UCSR0A", 0xC0}, {"UCSR0B", 0xC1}, {"UBRR0L", 0xC4}, {"ADCSRA", 0x7A},
    {"ADCSRB", 0x7B}, {"ADMUX", 0x7C},  {"DIDR0", 0x7E},  {"DIDR2", 0x7D},  {"SMCR", 0x53},
    {"OCR1AL", 0x88}, {"OCR1BL", 0x8A}, {"OCR2A", 0xB3},  {"OCR2B", 0xB4},  {"OCR3AL", 0x98},
    {"OCR3BL", 0x9A}, {"OCR3CL", 0x9C}, {"OCR4AL", 0xA8}, {"OCR4BL", 0xAA}, {"OCR4CL", 0xAC},
    {"OCR5AL", 0x128}, {"OCR5BL", 0x12A},
    {NULL, 0},
};
static const reg_t *REGS = REGS_328P;

/* Per channel: compare-output enable (register, bit), OCR, DIR (PORT register, bit), PWM pin
 * DDR (register, bit). Pin map of hal_avr.cpp. */
typedef struct {
    uint16_t com_reg;
    uint8_t com_bit;
    uint16_t ocr;
    uint16_t dir_reg;
    uint8_t dir_bit;
    uint16_t ddr_reg;
    uint8_t ddr_bit;
} chan_t;
static const chan_t CH_328P[6] = {
    {R_TCCR2A, 5, R_OCR2B, R_PORTD, 2, R_DDRD, 3},  {R_TCCR0A, 5, R_OCR0B, R_PORTD, 4, R_DDRD, 5},
    {R_TCCR0A, 7, R_OCR0A, R_PORTD, 7, R_DDRD, 6},  {R_TCCR1A, 7, R_OCR1AL, R_PORTB, 0, R_DDRB, 1},
    {R_TCCR1A, 5, R_OCR1BL, R_PORTB, 4, R_DDRB, 2}, {R_TCCR2A, 7, R_OCR2A, R_PORTB, 5, R_DDRB, 3},
};
/* The Mega's (data addresses of the ATmega2560): PWM on OC3B/C/A, OC4A/B/C, OC2B/A, OC1A/B,
 * OC5A/B; DIR on PA0..PA7, PC7..PC4. */
enum {
    M_PORTA = 0x22, M_PORTC = 0x28, M_DDRB = 0x24, M_DDRE = 0x2D, M_DDRH = 0x101, M_DDRL = 0x10A,
    M_TCCR1A = 0x80, M_TCCR2A = 0xB0, M_TCCR3A = 0x90, M_TCCR4A = 0xA0, M_TCCR5A = 0x120,
};
static const chan_t CH_2560[12] = {
    {M_TCCR3A, 5, 0x9A, M_PORTA, 0, M_DDRE, 4},  {M_TCCR3A, 3, 0x9C, M_PORTA, 1, M_DDRE, 5},
    {M_TCCR3A, 7, 0x98, M_PORTA, 2, M_DDRE, 3},  {M_TCCR4A, 7, 0xA8, M_PORTA, 3, M_DDRH, 3},
    {M_TCCR4A, 5, 0xAA, M_PORTA, 4, M_DDRH, 4},  {M_TCCR4A, 3, 0xAC, M_PORTA, 5, M_DDRH, 5},
    {M_TCCR2A, 5, 0xB4, M_PORTA, 6, M_DDRH, 6},  {M_TCCR2A, 7, 0xB3, M_PORTA, 7, M_DDRB, 4},
    {M_TCCR1A, 7, 0x88, M_PORTC, 7, M_DDRB, 5},  {M_TCCR1A, 5, 0x8A, M_PORTC, 6, M_DDRB, 6},
    {M_TCCR5A, 7, 0x128, M_PORTC, 5, M_DDRL, 3}, {M_TCCR5A, 5, 0x12A, M_PORTC, 4, M_DDRL, 4},
};
static const chan_t *CH = CH_328P;

/* The duty the pins of channel ch drive, in per mille: ceil(OCR x 1000 / 255) (the inverse
 * of the firmware's |duty| x 255 / 1000), signed by DIR; 0 when the compare output is off. */
static int16_t pin_duty(int ch) {
    const uint8_t *d = avr->data;
    if (!(d[CH[ch].com_reg] >> CH[ch].com_bit & 1)) return 0;
    if (!(d[CH[ch].ddr_reg] >> CH[ch].ddr_bit & 1)) return 0;
    unsigned v = d[CH[ch].ocr];
    if (v == 0) return 0;
    int16_t mag = (int16_t)((v * 1000u + 254u) / 255u);
    return (d[CH[ch].dir_reg] >> CH[ch].dir_bit & 1) ? mag : (int16_t)-mag;
}

static const uint16_t OUT_REGS_328P[] = {R_TCCR0A, R_TCCR1A, R_TCCR2A, R_OCR0A, R_OCR0B,
                                         R_OCR1AL, R_OCR1BL, R_OCR2A,  R_OCR2B, R_PORTB,
                                         R_PORTD,  R_DDRB,   R_DDRD};
static const uint16_t OUT_REGS_2560[] = {
    M_TCCR1A, M_TCCR2A, M_TCCR3A, M_TCCR4A, M_TCCR5A, 0x88, 0x8A, 0xB3, 0xB4, 0x98, 0x9A, 0x9C,
    0xA8,     0xAA,     0xAC,     0x128,    0x12A,    M_PORTA, M_PORTC, M_DDRB, M_DDRE, M_DDRH,
    M_DDRL};
#define MAX_OUT_REGS (sizeof OUT_REGS_2560 / sizeof OUT_REGS_2560[0])
static const uint16_t *OUT_REGS = OUT_REGS_328P;
static size_t N_OUT_REGS = sizeof OUT_REGS_328P / sizeof OUT_REGS_328P[0];
static uint8_t out_snapshot[MAX_OUT_REGS];

static void check_outputs(void) {
    /* cheap test first: did any register that shapes the outputs change? */
    int same = 1;
    for (size_t i = 0; i < N_OUT_REGS; ++i) {
        uint8_t v = avr->data[OUT_REGS[i]];
        if (v != out_snapshot[i]) {
            out_snapshot[i] = v;
            same = 0;
        }
    }
    if (same) return;
    for (int ch = 0; ch < nch; ++ch) {
        int16_t duty = pin_duty(ch);
        if (duty != out_duty[ch]) {
            out_duty[ch] = duty;
            if (outlog && outlog_len < MAX_OUTLOG) {
                outlog_buf[outlog_len].t_us = now_cycles() / CYCLES_PER_US;
                outlog_buf[outlog_len].ch = (uint8_t)ch;
                outlog_buf[outlog_len].duty = duty;
                ++outlog_len;
            }
        }
    }
}

/* After any reset, before the first instruction: what the bootloader does. */
static void after_reset(void) {
    const uint8_t flags = avr->data[R_MCUSR];
    const uint8_t EXTRF = 0x02, WDRF = 0x08;
    switch (boot_mode) {
        case BOOT_OPTI44: avr->data[R_MCUSR] = 0; break;  /* its watchdog exit: cleared too */
        case BOOT_OPTI6:
            avr->data[2] = (flags & EXTRF) ? WDRF : flags;  /* R2: its own watchdog exit */
            avr->data[R_MCUSR] = 0;
            break;
        case BOOT_OPTI8:
            avr->data[2] = (flags & EXTRF) ? (uint8_t)(flags | WDRF) : flags;
            break;
        case BOOT_STK500V2:
            /* clears MCUSR and hands nothing over; R2 holds whatever its code left there:
             * the worst case, a value that reads as flags (WDRF, BORF, PORF) */
            avr->data[R_MCUSR] = 0;
            avr->data[2] = 0x0D;
            break;
        default: break;
    }
    hanging = 0;
    last_mux = -1;
    clock_pending = clock_overflows != 0;
    ++resets;
    /* avr_reset() restores the extint module's strict level-trigger mode: every cycle would
     * poll D2/D3 again (10x slower after the first reset) */
    avr_extint_set_strict_lvl_trig(avr, 0, 0);
    avr_extint_set_strict_lvl_trig(avr, 1, 0);
}

static void do_reset(uint8_t mcusr) {
    const uint64_t before = avr->cycle;
    avr_reset(avr);
    reset_seen = 0;
    if (avr->cycle < before) cycle_base += before;
    last_cycle = avr->cycle;
    avr->data[R_MCUSR] = mcusr;
    after_reset();
}

/* avr_reset() calls avr->reset: note it, and act once the I/O modules have reset too */
static void (*mcu_reset)(struct avr_t *);
static void on_reset(struct avr_t *a) {
    if (mcu_reset) mcu_reset(a);
    reset_seen = 1;
}

static int simulate(uint64_t cycles) {
    uint64_t target = now_cycles() + cycles;
    while (now_cycles() < target) {
        /* instruction by instruction up to the next microsecond (or a reset); the checks
         * below (pins, watchdog, UART, RX feed) once a microsecond: their results are
         * reported in microseconds, and per instruction they cost as much as simavr's own
         * decoding of it */
        uint64_t us_end = (now_cycles() / CYCLES_PER_US + 1) * CYCLES_PER_US;
        if (us_end > target) us_end = target;
        do {
            int state = avr_run(avr);
            if (state == cpu_Done || state == cpu_Crashed) {
                outf("err cpu stopped (state %d) at pc 0x%x\n", state, avr->pc);
                return -1;
            }
            if (avr->cycle < last_cycle) cycle_base += last_cycle;  /* a reset restarted it */
            if (reset_seen) {  /* simavr reset the MCU itself (the watchdog) */
                reset_seen = 0;
                after_reset();
            }
            last_cycle = avr->cycle;
            if (avr->pc == rx_vector_pc && rx_isr_len < MAX_ADCLOG) {
                rx_isr_log[rx_isr_len++] = now_cycles();
            }
            if (clock_pending && avr->pc == clock_main_pc && micros_addr) {
                for (int k = 0; k < 4; ++k)
                    avr->data[micros_addr + k] = (uint8_t)(clock_overflows >> (8 * k));
                clock_pending = 0;
            }
            if (hanging && now_cycles() >= hang_until && avr->pc == hang_spin_pc &&
                avr->sreg[S_I]) {
                avr->pc = hang_saved_pc;
                hanging = 0;
            }
        } while (now_cycles() < us_end);
        if (rx_tail != rx_head) feed();
        check_outputs();
        fix_watchdog();
        fix_uart_timing();
    }
    return 0;
}


/* ------------------------------------------------------------------ real-time mode
 * `rt 1`: a thread of this library runs the MCU by itself, paced against CLOCK_MONOTONIC
 * (board cycle = anchor + 16 per elapsed us): it simulates up to the present in slices of at
 * most RT_SLICE_US, then sleeps until RT_TICK_US more board time is due (the sketch sleeps when
 * idle, so most of those cycles are cheap). A board behind the wall clock (the thread was not
 * scheduled, or simulating took long) catches up by simulating without sleeping, faster than
 * real time; only beyond `lag_us` does its time slip (counted).
 *
 * The host does not step it. It exchanges with it through a mailbox under its own lock (`xmu`):
 * `rx` and `inputs` leave bytes and sensor inputs there, `poll` takes what happened (bytes
 * sent, pin changes, resets, the pacing figures). The thread takes that lock only with
 * trylock, at slice boundaries: a host thread preempted while it holds it (a loaded machine)
 * costs the board nothing, the exchange waits for the next slice. The other commands take the
 * MCU's lock (`mu`), which the thread holds while it simulates and gives up while it sleeps
 * (and for at most RT_YIELD_US per slice while such a command waits). The host is woken
 * through the eventfd of simrun_rt_fd() when the board sent bytes, a pin changed, it reset, or
 * `notify_us` of board time passed since the last poll. */
#define RT_SLICE_US 500
#define RT_TICK_US 250
#define RT_YIELD_US 200
#define RT_NICE (-5)
#define RT_FIFO_PRIO 10

static pthread_mutex_t mu = PTHREAD_MUTEX_INITIALIZER;  /* the MCU */
static pthread_mutex_t cmu = PTHREAD_MUTEX_INITIALIZER; /* one command at a time */
static pthread_mutex_t xmu = PTHREAD_MUTEX_INITIALIZER; /* the mailbox */
static pthread_cond_t rt_cv;
static pthread_t rt_thread;
static int rt_thread_up, rt_quit, rt_on, rt_failed;
static int rt_waiting; /* commands waiting for the MCU's lock (atomic) */
static int rt_fd = -1;
static uint64_t rt_anchor_ns, rt_anchor_cycle, rt_slipped_cycles, rt_max_lag_cycles;
static uint64_t rt_notify_cycles, rt_lag_peak_cycles;
static double rt_rate = 1.0; /* board cycles per nominal cycle: 1 + ppm 1e-6 (`rt 1 ...`) */
static uint64_t rt_busy_ns, rt_run_ns0, rt_wake_late_ns, rt_slice_max_ns, rt_yield_ns;
static unsigned rt_slips;
static int rt_nice, rt_fifo, rt_prio_wanted, rt_prio_applied = -1;
static char rt_error[160];
static uint64_t rt_published_cycle; /* now_cycles() for readers without a lock (atomic) */

/* the mailbox (xmu) */
static uint8_t x_rx[QUEUE];
static size_t x_rx_len;
static int x_in_pending;
static double x_in_counts[MAXCH], x_in_sigma, x_in_rates[MAXCH];
static uint8_t x_tx[QUEUE];
static size_t x_tx_len;
static struct {
    uint64_t t_us;
    uint8_t ch;
    int16_t duty;
} x_out[MAX_OUTLOG];
static size_t x_out_len;
static int16_t x_duty[MAXCH];
static unsigned x_resets, x_resets_seen;
static int x_hanging, x_failed, x_notified;
static uint64_t x_cycle, x_poll_cycle, x_slipped, x_lag_peak, x_window_peak, x_busy_ns;
static uint64_t x_wake_late_ns, x_slice_max_ns, x_yield_ns;
static unsigned x_slips;
static char x_error[160];

static uint64_t mono_ns(void) {
    struct timespec ts;
    clock_gettime(CLOCK_MONOTONIC, &ts);
    return (uint64_t)ts.tv_sec * 1000000000ull + (uint64_t)ts.tv_nsec;
}

static struct timespec ts_of(uint64_t ns) {
    struct timespec ts = {(time_t)(ns / 1000000000ull), (long)(ns % 1000000000ull)};
    return ts;
}

/* the board cycle the wall clock asks for at `ns` (the board's clock runs at rt_rate) */
static uint64_t rt_target(uint64_t ns, uint64_t slipped) {
    const double cycles = (double)(ns - rt_anchor_ns) * CYCLES_PER_US / 1000.0 * rt_rate;
    return rt_anchor_cycle + (uint64_t)cycles - slipped;
}

/* the wall clock (ns) at which the board reaches `cycle` (the inverse of rt_target) */
static uint64_t rt_when(uint64_t cycle, uint64_t slipped) {
    const double cycles = (double)(cycle + slipped - rt_anchor_cycle);
    return rt_anchor_ns + (uint64_t)(cycles * 1000.0 / CYCLES_PER_US / rt_rate);
}

/* The pacing thread's priority: 0 leave it, 1 nice -5, 2 SCHED_FIFO (each where allowed,
 * falling back to the next lower). Run by the thread itself. */
static void rt_apply_priority(void) {
    if (rt_prio_wanted == rt_prio_applied) return;
    rt_prio_applied = rt_prio_wanted;
    const id_t tid = (id_t)gettid();
    struct sched_param sp = {.sched_priority = 0};
    rt_fifo = 0;
    if (rt_prio_wanted >= 2) {
        sp.sched_priority = RT_FIFO_PRIO;
        if (pthread_setschedparam(pthread_self(), SCHED_FIFO, &sp) == 0) {
            rt_fifo = RT_FIFO_PRIO;
        } else {
            /* no CAP_SYS_NICE, but a real-time limit granted to the user (limits.conf
             * `rtprio`, `ulimit -r`): as high as that allows */
            struct rlimit rl;
            if (getrlimit(RLIMIT_RTPRIO, &rl) == 0 && rl.rlim_cur >= 1) {
                sp.sched_priority = rl.rlim_cur < RT_FIFO_PRIO ? (int)rl.rlim_cur : RT_FIFO_PRIO;
                if (pthread_setschedparam(pthread_self(), SCHED_FIFO, &sp) == 0) {
                    rt_fifo = sp.sched_priority;
                }
            }
        }
    } else {
        pthread_setschedparam(pthread_self(), SCHED_OTHER, &sp);
    }
    if (setpriority(PRIO_PROCESS, tid, rt_prio_wanted >= 1 ? RT_NICE : 0) != 0) {
        /* not allowed: stays as it was */
    }
    errno = 0;
    rt_nice = getpriority(PRIO_PROCESS, tid);
}

/* Take the host's bytes and inputs from the mailbox, if it is free now. */
static void rt_exchange_in(void) {
    if (pthread_mutex_trylock(&xmu) != 0) return;
    for (size_t i = 0; i < x_rx_len; ++i) {
        rx_q[rx_head] = x_rx[i];
        rx_head = (rx_head + 1) % QUEUE;
    }
    x_rx_len = 0;
    if (x_in_pending) {
        for (int i = 0; i < nch; ++i) {
            adc_counts[i] = x_in_counts[i];
            adc_rate[i] = x_in_rates[i];
        }
        adc_sigma = x_in_sigma;
        adc_ref_cycle = x_poll_cycle;  /* the host computed them for the board time it polled */
        adc_use_counts = 1;
        x_in_pending = 0;
    }
    pthread_mutex_unlock(&xmu);
    if (rx_tail != rx_head) feed();
}

/* Leave what happened in the mailbox and wake the host if it has news; 0 if the mailbox was
 * busy (try again later). */
static int rt_exchange_out(uint64_t window_peak, int wait) {
    if (wait) {
        pthread_mutex_lock(&xmu);
    } else if (pthread_mutex_trylock(&xmu) != 0) {
        return 0;
    }
    for (size_t i = 0; i < tx_len && x_tx_len < QUEUE; ++i) x_tx[x_tx_len++] = tx_buf[i];
    tx_len = 0;
    for (size_t i = 0; i < outlog_len && x_out_len < MAX_OUTLOG; ++i) {
        x_out[x_out_len].t_us = outlog_buf[i].t_us;
        x_out[x_out_len].ch = outlog_buf[i].ch;
        x_out[x_out_len].duty = outlog_buf[i].duty;
        ++x_out_len;
    }
    outlog_len = 0;
    memcpy(x_duty, out_duty, sizeof x_duty);
    x_resets = resets;
    x_hanging = hanging;
    x_cycle = now_cycles();
    x_slipped = rt_slipped_cycles;
    x_slips = rt_slips;
    x_lag_peak = rt_lag_peak_cycles;
    if (window_peak > x_window_peak) x_window_peak = window_peak;
    x_busy_ns = rt_busy_ns;
    x_wake_late_ns = rt_wake_late_ns;
    x_slice_max_ns = rt_slice_max_ns;
    x_yield_ns = rt_yield_ns;
    if (rt_failed && !x_failed) {
        snprintf(x_error, sizeof x_error, "%s", rt_error[0] ? rt_error : "err cpu stopped\n");
        x_failed = 1;
    }
    int news = x_tx_len || x_out_len || x_resets != x_resets_seen || x_failed ||
               x_cycle - x_poll_cycle >= rt_notify_cycles;
    if (news && !x_notified && rt_fd >= 0) {
        uint64_t one = 1;
        if (write(rt_fd, &one, sizeof one) == (ssize_t)sizeof one) x_notified = 1;
    }
    pthread_mutex_unlock(&xmu);
    return 1;
}

static void *rt_main(void *arg) {
    (void)arg;
    pthread_mutex_lock(&mu);
    uint64_t window_peak = 0; /* the largest lag since the last hand-over to the mailbox */
    while (!rt_quit) {
        rt_apply_priority();
        if (!rt_on || rt_failed) {
            if (rt_failed) rt_exchange_out(window_peak, 1);
            pthread_cond_wait(&rt_cv, &mu);  /* nothing to run */
            continue;
        }
        if (__atomic_load_n(&rt_waiting, __ATOMIC_ACQUIRE) > 0) {
            /* a command that needs the MCU (rare while running: faults, `rt 0`): let it in,
             * but not for longer than RT_YIELD_US, whether or not its thread gets to run */
            uint64_t t0 = mono_ns();
            struct timespec ts = ts_of(t0 + RT_YIELD_US * 1000u);
            pthread_cond_timedwait(&rt_cv, &mu, &ts);
            rt_yield_ns += mono_ns() - t0;
            if (!rt_on || rt_quit) continue;
        }
        rt_exchange_in();
        uint64_t ns = mono_ns();
        uint64_t target = rt_target(ns, rt_slipped_cycles), cur = now_cycles();
        if (target > cur) {
            uint64_t lag = target - cur;
            if (lag > rt_lag_peak_cycles) rt_lag_peak_cycles = lag;
            if (lag > window_peak) window_peak = lag;
        }
        if (target > cur + rt_max_lag_cycles) {  /* too far behind: time slips */
            rt_slipped_cycles += target - cur - rt_max_lag_cycles;
            ++rt_slips;
            target = cur + rt_max_lag_cycles;
        }
        if (target > cur) {
            uint64_t n = target - cur;
            if (n > RT_SLICE_US * CYCLES_PER_US) n = RT_SLICE_US * CYCLES_PER_US;
            olen = 0;
            if (simulate(n) < 0) {
                snprintf(rt_error, sizeof rt_error, "%s", obuf ? obuf : "err cpu stopped\n");
                rt_failed = 1;
            }
            uint64_t took = mono_ns() - ns;
            rt_busy_ns += took;
            if (took > rt_slice_max_ns) rt_slice_max_ns = took;  /* slow, or preempted in it */
            __atomic_store_n(&rt_published_cycle, now_cycles(), __ATOMIC_RELEASE);
            if (rt_exchange_out(window_peak, 0)) window_peak = 0;
            continue;
        }
        /* caught up: hand over, then sleep until RT_TICK_US more board time is due (sooner,
         * to retry, if the mailbox was busy) */
        uint64_t wake;
        if (rt_exchange_out(window_peak, 0)) {
            window_peak = 0;
            wake = rt_when(cur + RT_TICK_US * CYCLES_PER_US, rt_slipped_cycles);
        } else {
            wake = ns + 50000u;
        }
        struct timespec ts = ts_of(wake);
        pthread_cond_timedwait(&rt_cv, &mu, &ts);
        /* how late past its due time the OS ran the thread again (woken by its timer or by
         * the host's bytes): the part of the lag that is the machine's */
        uint64_t back = mono_ns();
        if (back > wake && back - wake > rt_wake_late_ns) rt_wake_late_ns = back - wake;
    }
    pthread_mutex_unlock(&mu);
    return NULL;
}

/* `rt 1 <lag_us> <notify_us> [<priority 0|1|2> [<ppm>]]` / `rt 0`; called with the MCU's lock
 * held */
static int rt_command(void) {
    char *on = strtok(NULL, " \t\r\n");
    if (!on) return 0;
    if (!atoi(on)) {
        rt_on = 0;
        return 1;
    }
    char *lag = strtok(NULL, " \t\r\n");
    char *notify = strtok(NULL, " \t\r\n");
    char *prio = strtok(NULL, " \t\r\n");
    char *ppm = strtok(NULL, " \t\r\n");
    if (!lag || !notify) return 0;
    rt_prio_wanted = prio ? atoi(prio) : 1;
    const double rate = 1.0 + (ppm ? strtod(ppm, NULL) : 0.0) * 1e-6;
    if (!(rate > 0.9 && rate < 1.1)) return 0;
    rt_rate = rate;
    if (rt_fd < 0) rt_fd = eventfd(0, EFD_NONBLOCK | EFD_CLOEXEC);
    if (rt_fd < 0) {
        outf("err eventfd: %s\n", strerror(errno));
        return -1;
    }
    if (!rt_thread_up) {
        pthread_condattr_t attr;
        pthread_condattr_init(&attr);
        pthread_condattr_setclock(&attr, CLOCK_MONOTONIC);
        pthread_cond_init(&rt_cv, &attr);
        pthread_condattr_destroy(&attr);
        rt_quit = 0;
        rt_prio_applied = -1;
        if (pthread_create(&rt_thread, NULL, rt_main, NULL) != 0) {
            outf("err cannot start the real-time thread\n");
            return -1;
        }
        rt_thread_up = 1;
    }
    rt_max_lag_cycles = (uint64_t)strtoull(lag, NULL, 10) * CYCLES_PER_US;
    rt_notify_cycles = (uint64_t)strtoull(notify, NULL, 10) * CYCLES_PER_US;
    rt_anchor_ns = rt_run_ns0 = mono_ns();
    rt_anchor_cycle = now_cycles();
    rt_slipped_cycles = rt_lag_peak_cycles = rt_busy_ns = rt_wake_late_ns = 0;
    rt_slice_max_ns = rt_yield_ns = 0;
    rt_slips = 0;
    rt_failed = 0;
    rt_error[0] = 0;
    tx_len = outlog_len = 0;
    outlog = 1;
    pthread_mutex_lock(&xmu);
    x_rx_len = x_tx_len = x_out_len = 0;
    x_in_pending = x_failed = x_notified = 0;
    memcpy(x_duty, out_duty, sizeof x_duty);
    x_resets = x_resets_seen = resets;
    x_hanging = hanging;
    x_cycle = x_poll_cycle = rt_anchor_cycle;
    x_slipped = x_lag_peak = x_window_peak = x_busy_ns = x_wake_late_ns = 0;
    x_slice_max_ns = x_yield_ns = 0;
    x_slips = 0;
    pthread_mutex_unlock(&xmu);
    __atomic_store_n(&rt_published_cycle, now_cycles(), __ATOMIC_RELEASE);
    rt_on = 1;
    return 1;
}

/* `poll` (real time, from the mailbox): what the board did since the last poll, as `step`
 * reports it (the "O" lines always), then "R <lag us> <peak lag us> <slipped us> <slips>
 * <busy us> <wall us> <nice> <window peak lag us> <fifo priority> <late wake us> <slice max us>
 * <yielded us>": the lag at the board's
 * latest hand-over, the largest the pacing thread saw since `rt 1` and since the last poll
 * (measured each time before it simulates: the board is never further behind than that). */
static int poll_command(void) {
    const int live = rt_on;
    if (!live) rt_exchange_out(0, 1);  /* stopped (the MCU's lock held): as it is now */
    pthread_mutex_lock(&xmu);
    if (x_failed) {
        outf("%s", x_error);
        pthread_mutex_unlock(&xmu);
        return -1;
    }
    uint64_t ns = mono_ns(), cur = x_cycle;
    uint64_t target = live ? rt_target(ns, x_slipped) : cur;
    outf("S %llu ", (unsigned long long)(cur / CYCLES_PER_US));
    if (!x_tx_len) outf("-");
    for (size_t i = 0; i < x_tx_len; ++i) outf("%02x", x_tx[i]);
    for (int ch = 0; ch < nch; ++ch) outf(" %d", x_duty[ch]);
    outf(" %u %d\n", x_resets, x_hanging);
    for (size_t i = 0; i < x_out_len; ++i) {
        outf("O %llu %u %d\n", (unsigned long long)x_out[i].t_us, x_out[i].ch, x_out[i].duty);
    }
    outf("R %lld %llu %llu %u %llu %llu %d %llu %d %llu %llu %llu\n",
         (long long)((int64_t)(target - cur) / (int64_t)CYCLES_PER_US),
         (unsigned long long)(x_lag_peak / CYCLES_PER_US),
         (unsigned long long)(x_slipped / CYCLES_PER_US), x_slips,
         (unsigned long long)(x_busy_ns / 1000u), (unsigned long long)((ns - rt_run_ns0) / 1000u),
         rt_nice, (unsigned long long)(x_window_peak / CYCLES_PER_US), rt_fifo,
         (unsigned long long)(x_wake_late_ns / 1000u),
         (unsigned long long)(x_slice_max_ns / 1000u), (unsigned long long)(x_yield_ns / 1000u));
    x_tx_len = x_out_len = 0;
    x_resets_seen = x_resets;
    x_poll_cycle = cur;
    x_window_peak = 0;
    x_notified = 0;
    pthread_mutex_unlock(&xmu);
    if (rt_fd >= 0) {
        uint64_t drained;
        if (read(rt_fd, &drained, sizeof drained) < 0) { /* nothing pending */ }
    }
    return 1;
}

/* `rx` while the board runs in real time: into the mailbox, and wake the thread */
static int rt_rx(const char *hex) {
    pthread_mutex_lock(&xmu);
    for (size_t i = 0; hex[i] && x_rx_len < QUEUE; i += 2) {
        x_rx[x_rx_len++] = (uint8_t)(hexval(hex[i]) * 16 + hexval(hex[i + 1]));
    }
    pthread_mutex_unlock(&xmu);
    pthread_cond_signal(&rt_cv);
    return 1;
}

/* `xhold <us>` (tests): hold the mailbox for us, as a host thread preempted while it holds it */
static int rt_xhold(void) {
    char *us = strtok(NULL, " \t\r\n");
    if (!us) return 0;
    pthread_mutex_lock(&xmu);
    struct timespec ts = ts_of((uint64_t)strtoull(us, NULL, 10) * 1000u);
    nanosleep(&ts, NULL);
    pthread_mutex_unlock(&xmu);
    return 1;
}

/* `inputs` while the board runs in real time: into the mailbox */
static int rt_inputs(const double *v) {
    pthread_mutex_lock(&xmu);
    for (int i = 0; i < nch; ++i) {
        x_in_counts[i] = v[i];
        x_in_rates[i] = v[nch + 1 + i];
    }
    x_in_sigma = v[nch];
    x_in_pending = 1;
    pthread_mutex_unlock(&xmu);
    return 1;
}

static void rt_shutdown(void) {
    if (!rt_thread_up) return;
    __atomic_add_fetch(&rt_waiting, 1, __ATOMIC_ACQ_REL);
    pthread_mutex_lock(&mu);
    __atomic_sub_fetch(&rt_waiting, 1, __ATOMIC_ACQ_REL);
    rt_quit = 1;
    rt_on = 0;
    pthread_cond_broadcast(&rt_cv);
    pthread_mutex_unlock(&mu);
    pthread_join(rt_thread, NULL);
    pthread_cond_destroy(&rt_cv);
    rt_thread_up = 0;
}

static char *next_arg(void) { return strtok(NULL, " \t\r\n"); }

static int command(char *line) {
    char *cmd = strtok(line, " \t\r\n");
    if (!cmd) return 1;
    if (!strcmp(cmd, "rt")) return rt_command();
    if (!strcmp(cmd, "poll")) return poll_command();
    if (!strcmp(cmd, "xhold")) return rt_xhold();
    if (!strcmp(cmd, "rtclock")) {  /* the pacing: board cycle = rt_target(CLOCK_MONOTONIC) */
        outf("{\"anchor_ns\":%llu,\"anchor_cycle\":%llu,\"slipped_cycles\":%llu,"
             "\"rate\":%.12f}\n",
             (unsigned long long)rt_anchor_ns, (unsigned long long)rt_anchor_cycle,
             (unsigned long long)rt_slipped_cycles, rt_rate);
        return 1;
    }
    if (!strcmp(cmd, "inputs")) {  /* inputs <c0..c5> <sigma> <r0..r5>: as poll's */
        char *c0 = next_arg();
        if (!c0) return 0;
        double v[2 * MAXCH + 1];
        v[0] = strtod(c0, NULL);
        for (int i = 1; i < 2 * nch + 1; ++i) {
            char *a = next_arg();
            if (!a) return 0;
            v[i] = strtod(a, NULL);
        }
        if (rt_on) return rt_inputs(v);
        for (int i = 0; i < nch; ++i) {
            adc_counts[i] = v[i];
            adc_rate[i] = v[nch + 1 + i];
        }
        adc_sigma = v[nch];
        adc_ref_cycle = now_cycles();
        adc_use_counts = 1;
        return 1;
    }
    if (!strcmp(cmd, "run") || !strcmp(cmd, "step")) {
        if (rt_on) {
            outf("err the board runs in real time (rt 0 first)\n");
            return -1;
        }
        char *arg = next_arg();
        if (!arg) return 0;
        char *c0 = next_arg();
        if (c0) {  /* step <us> c0..c5 sigma: set the inputs as `adcc` does, in the same line */
            adc_counts[0] = strtod(c0, NULL);
            for (int i = 1; i < nch; ++i) {
                char *c = next_arg();
                if (!c) return 0;
                adc_counts[i] = strtod(c, NULL);
            }
            char *sg = next_arg();
            if (!sg) return 0;
            adc_sigma = strtod(sg, NULL);
            adc_use_counts = 1;
            memset(adc_rate, 0, sizeof adc_rate);
        }
        tx_len = 0;
        outlog_len = 0;
        if (simulate((uint64_t)strtoull(arg, NULL, 10) * CYCLES_PER_US) < 0) return -1;
        unsigned long long t_us = (unsigned long long)(now_cycles() / CYCLES_PER_US);
        if (cmd[0] == 'r') {
            outf("{\"t_us\":%llu,\"tx\":\"", t_us);
            for (size_t i = 0; i < tx_len; ++i) outf("%02x", tx_buf[i]);
            outf("\",\"tx_us\":[");
            for (size_t i = 0; i < tx_len; ++i) {
                outf("%s%llu", i ? "," : "", (unsigned long long)(tx_cycle[i] / CYCLES_PER_US));
            }
            outf("],\"resets\":%u,\"outs\":[", resets);
            for (size_t i = 0; i < outlog_len; ++i) {
                outf("%s[%llu,%u,%d]", i ? "," : "", (unsigned long long)outlog_buf[i].t_us,
                     outlog_buf[i].ch, outlog_buf[i].duty);
            }
            outf("]}\n");
        } else {
            outf("S %llu ", t_us);
            if (!tx_len) outf("-");
            for (size_t i = 0; i < tx_len; ++i) outf("%02x", tx_buf[i]);
            for (int ch = 0; ch < nch; ++ch) outf(" %d", out_duty[ch]);
            outf(" %u %d\n", resets, hanging);
            for (size_t i = 0; i < outlog_len; ++i) {
                outf("O %llu %u %d\n", (unsigned long long)outlog_buf[i].t_us, outlog_buf[i].ch,
                       outlog_buf[i].duty);
            }
        }
        return 1;
    }
    if (!strcmp(cmd, "rx")) {
        char *hex = next_arg();
        if (!hex || strlen(hex) % 2) return 0;
        for (size_t i = 0; hex[i]; ++i) {
            if (hexval(hex[i]) < 0) return 0;
        }
        if (rt_on) return rt_rx(hex);
        for (size_t i = 0; hex[i]; i += 2) {
            rx_q[rx_head] = (uint8_t)(hexval(hex[i]) * 16 + hexval(hex[i + 1]));
            rx_head = (rx_head + 1) % QUEUE;
        }
        return 1;
    }
    if (!strcmp(cmd, "adc")) {
        for (int i = 0; i < nch; ++i) {
            char *arg = next_arg();
            if (!arg) return 0;
            adc_mv[i] = (unsigned)strtoul(arg, NULL, 10);
        }
        adc_use_counts = 0;
        return 1;
    }
    if (!strcmp(cmd, "info")) {
        outf("{\"mcu\":\"%s\",\"channels\":%d}\n", mcu_name, nch);
        return 1;
    }
    if (!strcmp(cmd, "adcc")) {
        for (int i = 0; i < nch; ++i) {
            char *arg = next_arg();
            if (!arg) return 0;
            adc_counts[i] = strtod(arg, NULL);
        }
        char *arg = next_arg();
        if (!arg) return 0;
        adc_sigma = strtod(arg, NULL);
        adc_use_counts = 1;
        memset(adc_rate, 0, sizeof adc_rate);
        return 1;
    }
    if (!strcmp(cmd, "seed")) {
        char *arg = next_arg();
        if (!arg) return 0;
        rng_state = (uint64_t)strtoull(arg, NULL, 10) * 0x9E3779B97F4A7C15ull + 1;
        return 1;
    }
    if (!strcmp(cmd, "hiz")) {
        char *arg = next_arg();
        if (!arg) return 0;
        hiz_mask = (uint16_t)strtoul(arg, NULL, 0);
        return 1;
    }
    if (!strcmp(cmd, "regs")) {
        outf("{");
        for (size_t i = 0; REGS[i].name; ++i) {
            outf("%s\"%s\":%u", i ? "," : "", REGS[i].name, avr->data[REGS[i].addr]);
        }
        outf(",\"PC\":%u,\"R2\":%u}\n", avr->pc, avr->data[2]);
        return 1;
    }
    if (!strcmp(cmd, "peek")) {
        char *arg = next_arg();
        char *n = next_arg();
        if (!arg || !n) return 0;
        unsigned a = (unsigned)strtoul(arg, NULL, 0), k = (unsigned)strtoul(n, NULL, 0);
        outf("{\"bytes\":[");
        for (unsigned i = 0; i < k && a + i <= avr->ramend; ++i) outf("%s%u", i ? "," : "", avr->data[a + i]);
        outf("]}\n");
        return 1;
    }
    if (!strcmp(cmd, "jump")) {
        char *arg = next_arg();
        if (!arg) return 0;
        avr->pc = (uint32_t)strtoul(arg, NULL, 0);
        avr->sreg[S_I] = 1;
        return 1;
    }
    if (!strcmp(cmd, "cli")) {
        avr->sreg[S_I] = 0;
        return 1;
    }
    if (!strcmp(cmd, "hang")) {
        char *us = next_arg();
        char *spin = next_arg();
        char *at = next_arg();
        if (!us || !spin) return 0;
        const uint32_t at_pc = at ? (uint32_t)strtoul(at, NULL, 0) : UINT32_MAX;
        /* park only from the main loop: with interrupts enabled (not in an ISR or a critical
         * section), at an instruction boundary, and at `at` if given */
        while (!avr->sreg[S_I] || avr->state != cpu_Running || (at && avr->pc != at_pc)) {
            if (simulate(1) < 0) return -1;
        }
        hang_saved_pc = avr->pc;
        hang_spin_pc = (uint32_t)strtoul(spin, NULL, 0);
        avr->pc = hang_spin_pc;
        hang_until = now_cycles() + (uint64_t)strtoull(us, NULL, 10) * CYCLES_PER_US;
        hanging = 1;
        return 1;
    }
    if (!strcmp(cmd, "reset")) {
        char *arg = next_arg();
        if (!arg) return 0;
        do_reset((uint8_t)strtoul(arg, NULL, 0));
        return 1;
    }
    if (!strcmp(cmd, "boot")) {
        char *arg = next_arg();
        if (!arg) return 0;
        if (!strcmp(arg, "none")) boot_mode = BOOT_NONE;
        else if (!strcmp(arg, "optiboot44")) boot_mode = BOOT_OPTI44;
        else if (!strcmp(arg, "optiboot6")) boot_mode = BOOT_OPTI6;
        else if (!strcmp(arg, "optiboot8")) boot_mode = BOOT_OPTI8;
        else if (!strcmp(arg, "stk500v2")) boot_mode = BOOT_STK500V2;
        else return 0;
        if (now_cycles() == 0) {  /* before the first instruction: the power-on boot too */
            after_reset();
            --resets;
        }
        return 1;
    }
    if (!strcmp(cmd, "outlog")) {
        char *arg = next_arg();
        if (!arg) return 0;
        outlog = atoi(arg);
        return 1;
    }
    if (!strcmp(cmd, "adclog")) {
        outf("{\"acq_starts\":[");
        for (size_t i = 0; i < acq_start_len; ++i) {
            outf("%s%llu", i ? "," : "", (unsigned long long)acq_start_log[i]);
        }
        outf("],\"acq_micros\":[");
        for (size_t i = 0; i < acq_start_len; ++i) {
            outf("%s%lu", i ? "," : "", (unsigned long)acq_micros_log[i]);
        }
        outf("],\"conv\":[");
        for (size_t i = 0; i < conv_len; ++i) {
            outf("%s[%llu,%d]", i ? "," : "", (unsigned long long)conv_log[i].cycle, conv_log[i].ch);
        }
        outf("]}\n");
        acq_start_len = conv_len = 0;
        return 1;
    }
    if (!strcmp(cmd, "rxlog")) {
        outf("{\"rx_us\":[");
        for (size_t i = 0; i < rx_isr_len; ++i) {
            outf("%s%.4f", i ? "," : "", (double)rx_isr_log[i] / CYCLES_PER_US);
        }
        outf("]}\n");
        rx_isr_len = 0;
        return 1;
    }
    if (!strcmp(cmd, "uartstat")) {
        outf("{\"cycles_per_byte\":%llu}\n",
             (unsigned long long)(uart0 ? uart0->cycles_per_byte : 0));
        return 1;
    }
    if (!strcmp(cmd, "clock")) {
        char *main_pc = next_arg();
        char *overflows = next_arg();
        if (!main_pc || !overflows) return 0;
        clock_main_pc = (uint32_t)strtoul(main_pc, NULL, 0);
        clock_overflows = (uint32_t)strtoul(overflows, NULL, 0);
        if (now_cycles() == 0) clock_pending = clock_overflows != 0; /* the power-on start */
        return 1;
    }
    if (!strcmp(cmd, "microsaddr")) {
        char *arg = next_arg();
        if (!arg) return 0;
        micros_addr = (unsigned)strtoul(arg, NULL, 0) & 0xFFFF;
        return 1;
    }
    if (!strcmp(cmd, "sleepstat")) {
        outf("{\"sleep_cycles\":%llu,\"cycles\":%llu}\n", (unsigned long long)sleep_cycles,
               (unsigned long long)now_cycles());
        return 1;
    }
    return 0;
}

/* simavr's messages go to stderr, never into the replies (or a host program's stdout) */
static void log_to_stderr(struct avr_t *a, const int level, const char *format, va_list ap) {
    (void)a;
    if (level <= LOG_WARNING) vfprintf(stderr, format, ap);
}

/* The MCU an AVR ELF was linked for: its e_flags' machine (avr5: the ATmega328P, avr6: the
 * ATmega2560), unless SIMRUN_MCU names one; NULL if neither. */
static const char *elf_mcu(const char *elf) {
    const char *forced = getenv("SIMRUN_MCU");
    if (forced && *forced) return forced;
    unsigned char h[52];
    FILE *f = fopen(elf, "rb");
    if (!f) return NULL;
    size_t n = fread(h, 1, sizeof h, f);
    fclose(f);
    if (n < sizeof h || h[4] != 1 /* ELFCLASS32 */) return NULL;
    uint32_t flags = (uint32_t)h[36] | (uint32_t)h[37] << 8 | (uint32_t)h[38] << 16 |
                     (uint32_t)h[39] << 24;
    switch (flags & 0x7F) { /* EF_AVR_MACH */
        case 5: return "atmega328p";
        case 6: return "atmega2560";
        default: return NULL;
    }
}

/* Load `elf` into a fresh ATmega328P or ATmega2560 (elf_mcu); 0 on success. */
int simrun_open(const char *elf) {
    static elf_firmware_t fw;
    avr_global_logger_set(log_to_stderr);
    memset(&fw, 0, sizeof fw);
    const char *mcu = elf_mcu(elf);
    if (!mcu) return -3;
    if (!strcmp(mcu, "atmega2560")) {
        mcu_name = "atmega2560";
        nch = 12;
        CH = CH_2560;
        REGS = REGS_2560;
        OUT_REGS = OUT_REGS_2560;
        N_OUT_REGS = sizeof OUT_REGS_2560 / sizeof OUT_REGS_2560[0];
        rx_vector_pc = 25 * 4;
    } else if (!strcmp(mcu, "atmega328p")) {
        mcu_name = "atmega328p";
        nch = 6;
        CH = CH_328P;
        REGS = REGS_328P;
        OUT_REGS = OUT_REGS_328P;
        N_OUT_REGS = sizeof OUT_REGS_328P / sizeof OUT_REGS_328P[0];
        rx_vector_pc = 18 * 4;
    } else {
        return -3;
    }
    for (int i = 0; i < MAXCH; ++i) {
        adc_counts[i] = 511.5;
        adc_mv[i] = 2500;
    }
    if (elf_read_firmware(elf, &fw) != 0) return -1;
    avr = avr_make_mcu_by_name(mcu_name);
    if (!avr) return -2;
    avr_init(avr);
    avr_load_firmware(avr, &fw);
    avr->frequency = F_CPU;
    avr->vcc = avr->avcc = avr->aref = 5000;
    avr->sleep = no_sleep;
    avr->log = 0;
    mcu_reset = avr->reset;
    avr->reset = on_reset;

    uint32_t flags = 0;
    avr_ioctl(avr, AVR_IOCTL_UART_GET_FLAGS('0'), &flags);
    flags &= ~(uint32_t)(AVR_UART_FLAG_STDIO | AVR_UART_FLAG_POLL_SLEEP);
    avr_ioctl(avr, AVR_IOCTL_UART_SET_FLAGS('0'), &flags);
    uart_in = avr_io_getirq(avr, AVR_IOCTL_UART_GETIRQ('0'), UART_IRQ_INPUT);
    uart0 = NULL;
    for (avr_io_t *io = avr->io_port; io; io = io->next) {
        if (!strcmp(io->kind, "uart") && ((avr_uart_t *)io)->name == '0') uart0 = (avr_uart_t *)io;
    }
    avr_irq_register_notify(avr_io_getirq(avr, AVR_IOCTL_UART_GETIRQ('0'), UART_IRQ_OUTPUT),
                            on_tx, NULL);
    avr_irq_register_notify(avr_io_getirq(avr, AVR_IOCTL_UART_GETIRQ('0'), UART_IRQ_OUT_XON),
                            on_xon, NULL);
    avr_irq_register_notify(avr_io_getirq(avr, AVR_IOCTL_UART_GETIRQ('0'), UART_IRQ_OUT_XOFF),
                            on_xoff, NULL);
    for (int i = 0; i < (nch < 8 ? nch : 8); ++i) {
        adc_in[i] = avr_io_getirq(avr, AVR_IOCTL_ADC_GETIRQ, ADC_IRQ_ADC0 + i);
        avr_raise_irq(adc_in[i], 2500);
    }
    avr_irq_register_notify(avr_io_getirq(avr, AVR_IOCTL_ADC_GETIRQ, ADC_IRQ_OUT_TRIGGER),
                            on_adc_trigger, NULL);
    /* simavr's ADC holds the values of ADC0..7 only (adc_values[8]): ADC8..15 (MUX5..0 =
     * 1000xx) would read past them. Point those mux modes at ADC0..7's slots; the trigger
     * (on_adc_trigger) tells the channels apart by MUX5 and puts ADC8+k's voltage into slot k
     * just before the conversion reads it. */
    if (nch > 8) {
        for (avr_io_t *io = avr->io_port; io; io = io->next) {
            if (strcmp(io->kind, "adc")) continue;
            avr_adc_t *adc = (avr_adc_t *)io;
            for (int k = 0; k < 8; ++k) {
                if (adc->muxmode[0x20 + k].kind == ADC_MUX_SINGLE) adc->muxmode[0x20 + k].src = k;
            }
        }
    }
    /* INT0/INT1 are never enabled by the sketch, but simavr polls a low INT pin every cycle
     * in its strict level-trigger mode (D2/D3 are a DIR and a PWM pin, mostly low) */
    avr_extint_set_strict_lvl_trig(avr, 0, 0);
    avr_extint_set_strict_lvl_trig(avr, 1, 0);
    avr->data[R_MCUSR] = 0x01;  /* power-on */
    last_cycle = avr->cycle;
    /* a fresh state for every open (the library may be opened again in one process) */
    cycle_base = 0;
    resets = 0;
    reset_seen = 0;
    rx_head = rx_tail = 0;
    rx_xoff = 0;
    tx_len = 0;
    sleep_cycles = 0;
    acq_start_len = conv_len = 0;
    prev_conv_ch = -2;
    micros_addr = 0;
    clock_main_pc = clock_overflows = 0;
    clock_pending = 0;
    rt_rate = 1.0;
    rx_isr_len = 0;
    adc_use_counts = 0;
    adc_sigma = 0;
    hiz_mask = 0;
    last_mux = -1;
    boot_mode = BOOT_NONE;
    hanging = 0;
    outlog = 0;
    outlog_len = 0;
    memset(out_duty, 0, sizeof out_duty);
    memset(out_snapshot, 0, sizeof out_snapshot);
    memset(adc_rate, 0, sizeof adc_rate);
    rt_on = rt_failed = 0;
    rt_error[0] = 0;
    return 0;
}

/* Run one command line; return its whole reply (JSON/S/O lines, then "ok" or "err ...").
 * The text stays valid until the next call. */
const char *simrun_command(const char *line) {
    static char copy[1 << 17];
    static char *reply;
    static size_t reply_cap;
    pthread_mutex_lock(&cmu);
    /* real time: the host's exchanges go through the mailbox, never waiting for the board */
    size_t w = strspn(line, " \t");
    size_t n = strcspn(line + w, " \t\r\n");
    int fast = rt_on && ((n == 4 && !strncmp(line + w, "poll", 4)) ||
                         (n == 2 && !strncmp(line + w, "rx", 2)) ||
                         (n == 5 && !strncmp(line + w, "xhold", 5)) ||
                         (n == 6 && !strncmp(line + w, "inputs", 6)));
    if (!fast) {
        __atomic_add_fetch(&rt_waiting, 1, __ATOMIC_ACQ_REL);
        pthread_mutex_lock(&mu);
        __atomic_sub_fetch(&rt_waiting, 1, __ATOMIC_ACQ_REL);
    }
    snprintf(copy, sizeof copy, "%s", line);
    olen = 0;
    if (obuf) obuf[0] = 0;
    int r = command(copy);
    if (r >= 0) outf(r ? "ok\n" : "err bad command\n");  /* r < 0: already said err */
    /* the thread reuses obuf: hand out a copy */
    if (olen + 1 > reply_cap) {
        reply_cap = olen + 4096;
        char *grown = realloc(reply, reply_cap);
        if (!grown) abort();
        reply = grown;
    }
    memcpy(reply, obuf ? obuf : "", olen);
    reply[olen] = 0;
    if (!fast) {
        if (rt_thread_up) pthread_cond_broadcast(&rt_cv);
        pthread_mutex_unlock(&mu);
    }
    pthread_mutex_unlock(&cmu);
    return reply;
}

/* Where the board is, in us since the process started (as `poll`'s t_us), without waiting for
 * the lock: as of the pacing thread's latest slice (real time) or the latest `rt 1`. */
unsigned long long simrun_rt_now_us(void) {
    return (unsigned long long)(__atomic_load_n(&rt_published_cycle, __ATOMIC_ACQUIRE) /
                                CYCLES_PER_US);
}

/* The eventfd that becomes readable when the real-time board has news (-1 if none can be made). */
int simrun_rt_fd(void) {
    pthread_mutex_lock(&cmu);
    if (rt_fd < 0) rt_fd = eventfd(0, EFD_NONBLOCK | EFD_CLOEXEC);
    pthread_mutex_unlock(&cmu);
    return rt_fd;
}

/* Free the simulated MCU. */
void simrun_close(void) {
    rt_shutdown();
    if (rt_fd >= 0) close(rt_fd);
    rt_fd = -1;
    if (avr) avr_terminate(avr);
    avr = NULL;
}

#ifndef SIMRUN_LIBRARY
int main(int argc, char **argv) {
    if (argc != 2) {
        fprintf(stderr, "usage: %s cablectl.elf\n", argv[0]);
        return 2;
    }
    if (simrun_open(argv[1]) != 0) {
        fprintf(stderr, "cannot load %s\n", argv[1]);
        return 2;
    }
    static char line[1 << 17];
    while (fgets(line, sizeof line, stdin)) {
        fputs(simrun_command(line), stdout);
        fflush(stdout);
    }
    simrun_close();
    return 0;
}
#endif
