/*
 * fil_harness: run the echodrive firmware on simavr with its world in the loop.
 *
 *   fil_harness [--mode lockstep|free] [--reply-timeout-ms MS] [--pace X]
 *               [--uart flow|line] [--link PATH] FIRMWARE.elf
 *
 * stdout: the announcement "serial PATH" once the firmware runs, then world
 * records (D per control period, M on motor changes, T per trigger, B on
 * AVR resets, W/K from the 16-bit register model: fil_timer1.c, what
 * crosses the UART: fil_wire.c, O per byte an overrun lost: fil_link.c);
 * stdin: R records with the seven ranges, W (wait for a host), Q (wait for
 * it to leave) and K (the race probe). Logs go to stderr. The records are in
 * docs/firmware.md, "Firmware in the loop".
 */
#define _GNU_SOURCE
#include <errno.h>
#include <poll.h>
#include <signal.h>
#include <stdarg.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <time.h>
#include <unistd.h>

#include <avr_extint.h>
#include <avr_timer.h>
#include <sim_avr.h>
#include <sim_cycle_timers.h>
#include <sim_elf.h>

#include "fil.h"

#define UCSR0A_ADDR 0xC0 /* ATmega328P "Register Summary" */
#define UCSR0B_ADDR 0xC1
#define UBRR0L_ADDR 0xC4 /* UBRR0H above it */
#define RXEN0_BIT 4
#define U2X0_BIT 1
#define BOOT_LIMIT_CYCLES (F_CPU / 10UL) /* the firmware must enable its UART within 0.1 s */
#define FREE_CHUNK_CYCLES (F_CPU / 1000UL) /* free mode looks at its fds every 1 ms of AVR time */

enum mode { LOCKSTEP, FREE };

static struct fil F;
static volatile sig_atomic_t stop_requested;
static char line[256];
static size_t line_len;

static void on_signal(int sig)
{
    (void)sig;
    stop_requested = 1;
}

static void log_stderr(avr_t *avr, const int level, const char *format, va_list ap)
{
    (void)avr;
    if (level <= LOG_WARNING)
        vfprintf(stderr, format, ap);
}

static void no_wall_clock_sleep(avr_t *avr, avr_cycle_count_t how_long)
{
    (void)avr; /* simulated time only: sleeping skips cycles at once */
    (void)how_long;
}

static avr_cycle_count_t period_over(avr_t *avr, avr_cycle_count_t when, void *param)
{
    (void)avr;
    (void)when;
    ((struct fil *)param)->period_done = 1;
    return 0;
}

static void arm_period(struct fil *f)
{
    f->period_done = 0;
    avr_cycle_timer_register(f->avr, f->period_end - f->avr->cycle, period_over, f);
}

static void on_reset(avr_t *avr)
{
    /* simavr's reset cleared every cycle timer, the period's included. */
    F.resets++;
    printf("B %llu\n", (unsigned long long)(avr->cycle / FIL_CYCLES_PER_US));
    fil_parts_reset(&F);
    fil_sonar_reset(&F);
    fil_link_reset(&F);
    if (avr->cycle < F.period_end)
        arm_period(&F);
    else
        F.period_done = 1;
}

/* One world record: R (ranges, with the period's reply timeout), W, Q or K. */
struct record {
    char kind; /* 'R', 'W', 'Q', 'K' */
    int timeout_ms;
};

static struct record parse_world(const char *text, int reply_timeout_ms)
{
    unsigned long v[8];
    struct record r = {.kind = text[0], .timeout_ms = reply_timeout_ms};
    if (r.kind == 'W' || r.kind == 'Q') {
        if (sscanf(text + 1, "%lu", &v[0]) == 1) {
            r.timeout_ms = (int)v[0];
            return r;
        }
    } else if (r.kind == 'K') { /* K sensor: the race probe, fil_timer1.c */
        if (sscanf(text + 1, "%lu", &v[0]) == 1 && v[0] < ED_NUM_SENSORS) {
            F.timer16.probe_sensor = (int)v[0];
            return r;
        }
    } else if (r.kind == 'R') {
        int n = sscanf(text, "R %lu %lu %lu %lu %lu %lu %lu %lu", &v[0], &v[1], &v[2], &v[3],
                       &v[4], &v[5], &v[6], &v[7]);
        if (n >= 7) {
            uint16_t ranges[ED_NUM_SENSORS];
            for (int i = 0; i < 7; i++)
                ranges[i] = v[i] > 0xFFFFu ? 0xFFFFu : (uint16_t)v[i];
            fil_sonar_set(&F, ranges);
            if (n == 8)
                r.timeout_ms = (int)v[7];
            return r;
        }
    }
    fprintf(stderr, "fil: bad world record %s\n", text);
    exit(2);
}

/* The next world record; wait_ms < 0 blocks for one. Returns 1 with *out
 * filled, 0 if none came in time, or -1 at EOF (or on a stop signal). */
static int read_world(int wait_ms, int reply_timeout_ms, struct record *out)
{
    for (;;) {
        char *nl = memchr(line, '\n', line_len);
        if (nl) {
            *nl = '\0';
            int blank = line[0] == '\0';
            if (!blank)
                *out = parse_world(line, reply_timeout_ms);
            size_t used = (size_t)(nl - line) + 1;
            memmove(line, line + used, line_len - used);
            line_len -= used;
            if (blank)
                continue;
            return 1;
        }
        if (line_len >= sizeof line - 1) {
            fprintf(stderr, "fil: world record too long\n");
            exit(2);
        }
        struct pollfd p = {.fd = 0, .events = POLLIN};
        int ready = poll(&p, 1, wait_ms);
        if (ready < 0 && errno == EINTR) {
            if (stop_requested)
                return -1;
            continue;
        }
        if (ready <= 0)
            return 0;
        ssize_t n = read(0, line + line_len, sizeof line - 1 - line_len);
        if (n <= 0)
            return -1;
        line_len += (size_t)n;
    }
}

/* Run the AVR to the end of the period (free mode: or to cycle limit). */
static void run(enum mode mode, int reply_timeout_ms, avr_cycle_count_t limit)
{
    while (!F.period_done && F.avr->cycle < limit) {
        int state = avr_run(F.avr);
        if (state == cpu_Done || state == cpu_Crashed) {
            fprintf(stderr, "fil: the AVR stopped (state %d) at cycle %llu\n", state,
                    (unsigned long long)F.avr->cycle);
            exit(3);
        }
        if (!F.link.sensor_frame_sent)
            continue;
        F.link.sensor_frame_sent = 0;
        fil_link_flush(&F);
        if (mode == LOCKSTEP) {
            /* The AVR waits, frozen, for the host's answer to this sweep. */
            if (!fil_link_wait_frame(&F, reply_timeout_ms) && fil_link_hears(&F) &&
                reply_timeout_ms > 0)
                printf("L %llu %u\n", (unsigned long long)(F.avr->cycle / FIL_CYCLES_PER_US),
                       (unsigned)F.link.last_sensor_seq);
            fil_link_push(&F);
        }
    }
}

static void end_period(uint32_t k)
{
    double now[2], mean[2];
    fil_link_flush(&F);
    fil_meter_period(&F, F.period_end, now, mean);
    printf("D %lu %llu %.1f %.1f %.1f %.1f %lu\n", (unsigned long)k,
           (unsigned long long)(F.period_end / FIL_CYCLES_PER_US), now[0], now[1], mean[0],
           mean[1], (unsigned long)F.resets);
    fflush(stdout);
    F.period_end += FIL_PERIOD_CYCLES;
    arm_period(&F);
}

static double wall_s(void)
{
    struct timespec ts;
    clock_gettime(CLOCK_MONOTONIC, &ts);
    return (double)ts.tv_sec + ts.tv_nsec * 1e-9;
}

static unsigned long long avr_us(void)
{
    return (unsigned long long)(F.avr->cycle / FIL_CYCLES_PER_US);
}

/* W: the AVR frozen until a host hears it (or the timeout), so a run starts
 * the same way whenever the host comes. Answers "P t_us 0|1". */
static void wait_for_host(int timeout_ms)
{
    fil_link_wait_host(&F, 1, timeout_ms);
    printf("P %llu %d\n", avr_us(), fil_link_hears(&F));
    fflush(stdout);
}

/* Q: the world is done. Wait until the host has closed the port (or the
 * timeout), deliver what it sent last (its exit STOP), run the AVR long
 * enough to take it in, and answer "Q t_us". */
#define QUIESCE_CYCLES (5UL * F_CPU / 1000UL) /* 5 ms: a maximum frame needs 5.4 ms of line */
static void quiesce(int timeout_ms)
{
    fil_link_flush(&F);
    fil_link_wait_host(&F, 0, timeout_ms);
    fil_link_push(&F);
    run(FREE, 0, F.avr->cycle + QUIESCE_CYCLES);
    printf("Q %llu\n", avr_us());
    fflush(stdout);
}

static int other_record(const struct record *r)
{
    if (r->kind == 'W')
        wait_for_host(r->timeout_ms);
    else if (r->kind == 'Q')
        quiesce(r->timeout_ms);
    return r->kind != 'R';
}

static void serve_lockstep(int reply_timeout_ms)
{
    struct record r;
    for (uint32_t k = 0; !stop_requested;) {
        if (read_world(-1, reply_timeout_ms, &r) < 0)
            return;
        if (other_record(&r))
            continue;
        fil_link_poll(&F); /* the host's presence and bytes, at the period start */
        fil_link_push(&F);
        run(LOCKSTEP, r.timeout_ms, (avr_cycle_count_t)-1);
        end_period(k++);
    }
}

static void serve_free(double pace)
{
    double t0 = wall_s();
    struct record r;
    for (uint32_t k = 0; !stop_requested;) {
        int got;
        while ((got = read_world(0, 0, &r)) > 0)
            other_record(&r);
        if (got < 0)
            return;
        fil_link_poll(&F);
        fil_link_push(&F);
        run(FREE, 0, F.avr->cycle + FREE_CHUNK_CYCLES);
        fil_link_flush(&F);
        if (F.period_done)
            end_period(k++);
        if (pace > 0) { /* hold AVR time to pace x wall time */
            double ahead = (double)F.avr->cycle / F_CPU / pace - (wall_s() - t0);
            if (ahead > 0) {
                struct pollfd p[2] = {{.fd = 0, .events = POLLIN},
                                      {.fd = F.link.master, .events = POLLIN}};
                poll(p, F.link.host ? 2 : 1, (int)(ahead * 1000.0));
            }
        }
    }
}

static void usage(void)
{
    fprintf(stderr, "usage: fil_harness [--mode lockstep|free] [--reply-timeout-ms MS] "
                    "[--pace X] [--uart flow|line] [--link PATH] FIRMWARE.elf\n");
    exit(2);
}

int main(int argc, char **argv)
{
    enum mode mode = LOCKSTEP;
    int reply_timeout_ms = 200;
    double pace = 0.0;
    int line_rate = 0;
    const char *link = NULL, *elf = NULL;
    for (int i = 1; i < argc; i++) {
        if (!strcmp(argv[i], "--mode") && i + 1 < argc) {
            i++;
            if (!strcmp(argv[i], "free"))
                mode = FREE;
            else if (strcmp(argv[i], "lockstep"))
                usage();
        } else if (!strcmp(argv[i], "--reply-timeout-ms") && i + 1 < argc) {
            reply_timeout_ms = atoi(argv[++i]);
        } else if (!strcmp(argv[i], "--pace") && i + 1 < argc) {
            pace = atof(argv[++i]);
        } else if (!strcmp(argv[i], "--uart") && i + 1 < argc) {
            i++;
            if (!strcmp(argv[i], "line"))
                line_rate = 1;
            else if (strcmp(argv[i], "flow"))
                usage();
        } else if (!strcmp(argv[i], "--link") && i + 1 < argc) {
            link = argv[++i];
        } else if (argv[i][0] != '-' && !elf) {
            elf = argv[i];
        } else {
            usage();
        }
    }
    if (!elf)
        usage();
    signal(SIGTERM, on_signal);
    signal(SIGINT, on_signal);
    signal(SIGPIPE, SIG_IGN);
    avr_global_logger_set(log_stderr);

    elf_firmware_t fw;
    memset(&fw, 0, sizeof fw);
    if (elf_read_firmware(elf, &fw)) {
        fprintf(stderr, "fil: cannot read firmware %s\n", elf);
        return 2;
    }
    if (!fw.mmcu[0])
        snprintf(fw.mmcu, sizeof fw.mmcu, "atmega328p");
    if (!fw.frequency)
        fw.frequency = F_CPU;
    F.avr = avr_make_mcu_by_name(fw.mmcu);
    if (!F.avr || avr_init(F.avr)) {
        fprintf(stderr, "fil: simavr has no %s\n", fw.mmcu);
        return 2;
    }
    avr_load_firmware(F.avr, &fw);
    F.avr->log = LOG_WARNING;
    F.avr->sleep = no_wall_clock_sleep;
    F.avr->reset = on_reset;
    /* INT0/INT1 share pins with trigger lines B and C. The firmware leaves
     * them disabled, but simavr polls a low level-triggered pin every
     * cycle unless told not to; that would only slow the simulation. */
    avr_extint_set_strict_lvl_trig(F.avr, 0, 0);
    avr_extint_set_strict_lvl_trig(F.avr, 1, 0);
    if (fil_link_open(&F, link)) {
        perror("fil: pty");
        return 2;
    }
    fil_parts_attach(&F);
    fil_sonar_attach(&F);
    fil_timer1_attach(&F);
    fil_link_attach(&F, line_rate);
    F.period_end = FIL_PERIOD_CYCLES;
    arm_period(&F);

    /* Boot until the firmware has its receiver on: then it can serve. */
    while (!(F.avr->data[UCSR0B_ADDR] & (1u << RXEN0_BIT))) {
        int state = avr_run(F.avr);
        if (F.avr->cycle > BOOT_LIMIT_CYCLES || state == cpu_Done || state == cpu_Crashed) {
            fprintf(stderr, "fil: the firmware did not enable its UART receiver\n");
            return 3;
        }
    }
    unsigned ubrr = F.avr->data[UBRR0L_ADDR] | (F.avr->data[UBRR0L_ADDR + 1] & 0x0F) << 8;
    unsigned u2x = (F.avr->data[UCSR0A_ADDR] >> U2X0_BIT) & 1u;
    fprintf(stderr, "fil: UART0 at %lu bit/s (UBRR0 %u, U2X0 %u)\n",
            (unsigned long)(F_CPU / ((u2x ? 8UL : 16UL) * (ubrr + 1u))), ubrr, u2x);
    printf("serial %s\n", F.link.path);
    fflush(stdout);

    if (mode == LOCKSTEP)
        serve_lockstep(reply_timeout_ms);
    else
        serve_free(pace);
    fflush(stdout);
    fil_link_close(&F);
    fprintf(stderr,
            "fil: %llu cycles, %lu pings, %lu short triggers, %lu resets, %lu torn 16-bit "
            "writes, %lu bytes lost to overruns\n",
            (unsigned long long)F.avr->cycle, (unsigned long)F.sonar.pings,
            (unsigned long)F.sonar.short_triggers, (unsigned long)F.resets,
            (unsigned long)F.timer16.torn, (unsigned long)F.link.overrun_bytes);
    return 0;
}
