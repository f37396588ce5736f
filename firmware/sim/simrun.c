/* Runs the real cablectl ELF in simavr (ATmega328P, 16 MHz) and exposes its UART, ADC inputs
 * and registers to a line protocol on stdin/stdout, for tests/firmware/test_firmware_simavr.py.
 * Simulated time only advances inside `run`, so results do not depend on the host's speed.
 *
 *   run <us>               simulate; prints {"t_us": now, "tx": hex, "tx_us": [per-byte times]}
 *   rx <hex>               queue bytes for the board's RX pin (sent at 250000 baud during runs)
 *   adc <mV0> ... <mV5>    voltages on A0..A5 (AVcc = 5000 mV)
 *   regs                   {"PORTB": n, ...} selected I/O registers
 *   jump <byte address>    set the PC there with interrupts enabled (to fake a hung main loop)
 *
 * Every reply ends with a line "ok" (or "err <reason>").
 */
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "avr_adc.h"
#include "avr_uart.h"
#include "sim_avr.h"
#include "sim_elf.h"

#define F_CPU 16000000u
#define QUEUE 65536

static avr_t *avr;
static avr_irq_t *uart_in;
static avr_irq_t *adc_in[6];

static uint8_t rx_q[QUEUE];
static size_t rx_head, rx_tail;
static int rx_xoff;

static uint8_t tx_buf[QUEUE];
static uint64_t tx_cycle[QUEUE];
static size_t tx_len;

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
        tx_cycle[tx_len] = avr->cycle;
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

static void no_sleep(avr_t *a, avr_cycle_count_t how_long) {
    (void)a;
    (void)how_long;
}

static int hexval(char c) {
    if (c >= '0' && c <= '9') return c - '0';
    if (c >= 'a' && c <= 'f') return c - 'a' + 10;
    if (c >= 'A' && c <= 'F') return c - 'A' + 10;
    return -1;
}

static const struct {
    const char *name;
    uint16_t addr;
} REGS[] = {
    {"PORTB", 0x25},  {"DDRB", 0x24},   {"PORTD", 0x2B},  {"DDRD", 0x2A},  {"TCCR0A", 0x44},
    {"TCCR0B", 0x45}, {"OCR0A", 0x47},  {"OCR0B", 0x48},  {"TCCR1A", 0x80}, {"TCCR1B", 0x81},
    {"OCR1AL", 0x88}, {"OCR1BL", 0x8A}, {"TCCR2A", 0xB0}, {"TCCR2B", 0xB1}, {"OCR2A", 0xB3},
    {"OCR2B", 0xB4},  {"MCUSR", 0x54},  {"WDTCSR", 0x60}, {"UCSR0A", 0xC0}, {"UCSR0B", 0xC1},
    {"UBRR0L", 0xC4}, {"ADCSRA", 0x7A}, {"ADMUX", 0x7C},  {"DIDR0", 0x7E},
};

static int command(char *line) {
    char *cmd = strtok(line, " \t\r\n");
    if (!cmd) return 1;
    if (!strcmp(cmd, "run")) {
        char *arg = strtok(NULL, " \t\r\n");
        if (!arg) return 0;
        uint64_t target = avr->cycle + (uint64_t)strtoull(arg, NULL, 10) * (F_CPU / 1000000u);
        tx_len = 0;
        while (avr->cycle < target) {
            int state = avr_run(avr);
            if (state == cpu_Done || state == cpu_Crashed) {
                printf("err cpu stopped (state %d) at pc 0x%x\n", state, avr->pc);
                return -1;
            }
            if (rx_tail != rx_head) feed();
        }
        printf("{\"t_us\":%llu,\"tx\":\"", (unsigned long long)(avr->cycle / (F_CPU / 1000000u)));
        for (size_t i = 0; i < tx_len; ++i) printf("%02x", tx_buf[i]);
        printf("\",\"tx_us\":[");
        for (size_t i = 0; i < tx_len; ++i) {
            printf("%s%llu", i ? "," : "", (unsigned long long)(tx_cycle[i] / (F_CPU / 1000000u)));
        }
        printf("]}\n");
        return 1;
    }
    if (!strcmp(cmd, "rx")) {
        char *hex = strtok(NULL, " \t\r\n");
        if (!hex || strlen(hex) % 2) return 0;
        for (size_t i = 0; hex[i]; i += 2) {
            int hi = hexval(hex[i]), lo = hexval(hex[i + 1]);
            if (hi < 0 || lo < 0) return 0;
            rx_q[rx_head] = (uint8_t)(hi * 16 + lo);
            rx_head = (rx_head + 1) % QUEUE;
        }
        return 1;
    }
    if (!strcmp(cmd, "adc")) {
        for (int i = 0; i < 6; ++i) {
            char *arg = strtok(NULL, " \t\r\n");
            if (!arg) return 0;
            avr_raise_irq(adc_in[i], (uint32_t)strtoul(arg, NULL, 10));
        }
        return 1;
    }
    if (!strcmp(cmd, "regs")) {
        printf("{");
        for (size_t i = 0; i < sizeof REGS / sizeof REGS[0]; ++i) {
            printf("%s\"%s\":%u", i ? "," : "", REGS[i].name, avr->data[REGS[i].addr]);
        }
        printf(",\"PC\":%u}\n", avr->pc);
        return 1;
    }
    if (!strcmp(cmd, "jump")) {
        char *arg = strtok(NULL, " \t\r\n");
        if (!arg) return 0;
        avr->pc = (uint32_t)strtoul(arg, NULL, 0);
        avr->sreg[S_I] = 1;
        return 1;
    }
    return 0;
}

int main(int argc, char **argv) {
    if (argc != 2) {
        fprintf(stderr, "usage: %s cablectl.elf\n", argv[0]);
        return 2;
    }
    elf_firmware_t fw;
    memset(&fw, 0, sizeof fw);
    if (elf_read_firmware(argv[1], &fw) != 0) {
        fprintf(stderr, "cannot read %s\n", argv[1]);
        return 2;
    }
    avr = avr_make_mcu_by_name("atmega328p");
    if (!avr) return 2;
    avr_init(avr);
    avr_load_firmware(avr, &fw);
    avr->frequency = F_CPU;
    avr->vcc = avr->avcc = avr->aref = 5000;
    avr->sleep = no_sleep;

    uint32_t flags = 0;
    avr_ioctl(avr, AVR_IOCTL_UART_GET_FLAGS('0'), &flags);
    flags &= ~(uint32_t)(AVR_UART_FLAG_STDIO | AVR_UART_FLAG_POLL_SLEEP);
    avr_ioctl(avr, AVR_IOCTL_UART_SET_FLAGS('0'), &flags);
    uart_in = avr_io_getirq(avr, AVR_IOCTL_UART_GETIRQ('0'), UART_IRQ_INPUT);
    avr_irq_register_notify(avr_io_getirq(avr, AVR_IOCTL_UART_GETIRQ('0'), UART_IRQ_OUTPUT),
                            on_tx, NULL);
    avr_irq_register_notify(avr_io_getirq(avr, AVR_IOCTL_UART_GETIRQ('0'), UART_IRQ_OUT_XON),
                            on_xon, NULL);
    avr_irq_register_notify(avr_io_getirq(avr, AVR_IOCTL_UART_GETIRQ('0'), UART_IRQ_OUT_XOFF),
                            on_xoff, NULL);
    for (int i = 0; i < 6; ++i) {
        adc_in[i] = avr_io_getirq(avr, AVR_IOCTL_ADC_GETIRQ, ADC_IRQ_ADC0 + i);
        avr_raise_irq(adc_in[i], 2500);
    }

    char line[1 << 17];
    while (fgets(line, sizeof line, stdin)) {
        int r = command(line);
        if (r < 0) {
            fflush(stdout);
            continue;
        }
        printf(r ? "ok\n" : "err bad command\n");
        fflush(stdout);
    }
    return 0;
}
