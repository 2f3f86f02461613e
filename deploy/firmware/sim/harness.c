/*
 * Runs zflock_motor.elf on a simulated ATmega328P (simavr) in real time, with its UART0 on
 * a pseudo-terminal, so a host can drive the firmware exactly as it drives a board on a
 * USB-serial line:
 *
 *     zflock_motor_sim zflock_motor.elf [F_CPU]
 *     zflock_motor_sim --bootloader optiboot_atmega328.hex [F_CPU]
 *
 * The second form is a board as it leaves the factory: empty flash but for a bootloader
 * (an Intel hex file, in the boot section, where an Uno's fuses start it), so that
 * `make flash PORT=PTY` uploads the firmware through it. An Uno's host resets it by opening
 * the port (DTR), and its bootloader then waits (optiboot: 1 s) for an upload; a
 * pseudo-terminal has no DTR, so this board stays in reset until a line "reset" on stdin
 * (the host's word that it has opened the port), then starts as after an external reset.
 *
 * Prints "pty PATH" once the terminal exists, then one line whenever the motor outputs
 * change:  "out T_US OCR0A OCR0B TCCR0A PORTB PORTD"  (simulated microseconds, registers
 * in decimal). Ends on SIGTERM, SIGINT or when stdin closes.
 */
#define _GNU_SOURCE
#include <poll.h>
#include <signal.h>
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <time.h>
#include <unistd.h>

#include <simavr/parts/uart_pty.h>
#include <simavr/sim_avr.h>
#include <simavr/sim_elf.h>
#include <simavr/sim_hex.h>

/* data-space addresses of the ATmega328P registers the firmware drives */
enum { REG_PORTB = 0x25, REG_PORTD = 0x2B, REG_MCUSR = 0x54, REG_TCCR0A = 0x44, REG_OCR0A = 0x47, REG_OCR0B = 0x48 };
enum { EXTRF = 0x02 };

static volatile sig_atomic_t stop;

static void on_signal(int sig) { (void)sig; stop = 1; }

static uint64_t wall_ns(void)
{
    struct timespec ts;
    clock_gettime(CLOCK_MONOTONIC, &ts);
    return (uint64_t)ts.tv_sec * 1000000000ull + (uint64_t)ts.tv_nsec;
}

/* whether stdin has closed: the host's way to end the harness */
static int stdin_closed(void)
{
    struct pollfd in = {.fd = 0, .events = POLLIN};
    char buf[64];
    return poll(&in, 1, 0) > 0 && (in.revents & (POLLHUP | POLLIN)) && read(0, buf, sizeof buf) <= 0;
}

int main(int argc, char **argv)
{
    elf_firmware_t firmware;
    uart_pty_t pty;
    avr_t *avr;
    uint8_t last[5] = {0xFF, 0xFF, 0xFF, 0xFF, 0xFF};
    uint64_t start, checks = 0;
    int boot = argc > 1 && strcmp(argv[1], "--bootloader") == 0;
    const char *image = argc > 1 + boot ? argv[1 + boot] : NULL;
    unsigned long frequency = argc > 2 + boot ? strtoul(argv[2 + boot], NULL, 10) : 16000000ul;

    if (image == NULL) {
        fprintf(stderr, "usage: %s FIRMWARE.elf [F_CPU] | --bootloader BOOTLOADER.hex [F_CPU]\n", argv[0]);
        return 2;
    }
    avr = avr_make_mcu_by_name("atmega328p");
    if (!avr) {
        fprintf(stderr, "error: simavr has no atmega328p\n");
        return 1;
    }
    avr_init(avr);
    if (boot) {
        ihex_chunk_p chunks = NULL;
        int count = read_ihex_chunks(image, &chunks);
        uint32_t base = avr->flashend + 1;
        if (count <= 0) {
            fprintf(stderr, "error: cannot read bootloader %s\n", image);
            return 2;
        }
        for (int k = 0; k < count; k++) {
            if (chunks[k].baseaddr + chunks[k].size > avr->flashend + 1) {
                fprintf(stderr, "error: bootloader %s: a record past the end of flash\n", image);
                return 2;
            }
            memcpy(avr->flash + chunks[k].baseaddr, chunks[k].data, chunks[k].size);
            if (chunks[k].baseaddr < base)
                base = chunks[k].baseaddr;
        }
        free_ihex_chunks(chunks);
        avr->reset_pc = avr->pc = base; /* BOOTRST: every reset starts the bootloader */
        avr->codeend = avr->flashend;
    } else {
        memset(&firmware, 0, sizeof firmware);
        if (elf_read_firmware(image, &firmware) != 0) {
            fprintf(stderr, "error: cannot read firmware %s\n", image);
            return 2;
        }
        firmware.frequency = (uint32_t)frequency;
        avr_load_firmware(avr, &firmware);
    }
    avr->frequency = (uint32_t)frequency;

    uart_pty_init(avr, &pty);
    uart_pty_connect(&pty, '0');
    printf("pty %s\n", pty.pty.slavename);
    fflush(stdout);

    signal(SIGTERM, on_signal);
    signal(SIGINT, on_signal);
    if (boot) {
        char word[16];
        if (fgets(word, sizeof word, stdin) == NULL || strcmp(word, "reset\n") != 0)
            return 0; /* stdin closed (or not the word) before the reset: ended */
        avr->data[REG_MCUSR] = EXTRF; /* the bootloader waits for an upload after this reset only */
    }
    start = wall_ns();
    while (!stop) {
        int state = avr_run(avr);
        if (state == cpu_Done || state == cpu_Crashed) {
            fprintf(stderr, "error: the firmware stopped (state %d)\n", state);
            break;
        }
        uint8_t now[5] = {avr->data[REG_OCR0A], avr->data[REG_OCR0B], avr->data[REG_TCCR0A],
                          avr->data[REG_PORTB], avr->data[REG_PORTD]};
        if (memcmp(now, last, sizeof now) != 0) {
            memcpy(last, now, sizeof now);
            printf("out %llu %u %u %u %u %u\n", (unsigned long long)(avr->cycle * 1000000ull / frequency),
                   now[0], now[1], now[2], now[3], now[4]);
            fflush(stdout);
        }
        if (++checks % 4096 == 0) {
            /* real time: the firmware's 0.1 s watchdog must mean 0.1 s to the host */
            uint64_t sim = avr->cycle * 1000000000ull / frequency, wall = wall_ns() - start;
            if (sim > wall + 1000000ull)
                usleep((useconds_t)((sim - wall) / 1000));
            if (stdin_closed())
                break;
        }
    }
    /* no uart_pty_stop: it signals the pty thread and joins it, and hangs when the signal
       lands outside the thread's select; exiting ends the thread and closes the terminal */
    return 0;
}
