/*
 * Firmware-in-the-loop harness: the echodrive firmware ELF on simavr's
 * ATmega328P, its UART on a pty for the car computer, seven simulated
 * HC-SR04s and a meter on the motor pins, driven by a world process over
 * stdin/stdout (the records are in docs/firmware.md, "Firmware in the loop").
 */
#ifndef ECHODRIVE_FIL_H
#define ECHODRIVE_FIL_H

#include <stddef.h>
#include <stdint.h>

#include <sim_avr.h>

#include "board_config.h"
#include "codec.h"
#include "device.h"

#define FIL_CYCLES_PER_US (F_CPU / 1000000UL)
/* One control period of the simulator, 0.1 s, in AVR cycles (1,600,000). */
#define FIL_PERIOD_CYCLES (F_CPU / 10UL)
/* World range values beyond the valid mm (docs/firmware.md, "Firmware in
 * the loop"): the ping gets no echo (the module's 38 ms timeout pulse); the
 * module misses the trigger (no pulse: a dead module if it lasts); nothing
 * is on the line (it floats, or reads the AVR's pull-up); the module holds
 * its line high; a clone's no-echo pulse of over 100 ms. */
#define FIL_RANGE_NO_ECHO 0xFFFFu
#define FIL_RANGE_ABSENT 0xFFFEu
#define FIL_RANGE_UNPLUGGED 0xFFFDu
#define FIL_RANGE_STUCK_HIGH 0xFFFCu
#define FIL_RANGE_LONG_NO_ECHO 0xFFFBu
#define FIL_LONG_NO_ECHO_US 130000u /* [us] */
/* A host that just opened the pty hears the device this long later, wall
 * clock: pyserial flushes its input right after opening, which would eat
 * bytes written in between (the emulator waits as long, HOST_SETTLE_S). */
#define FIL_HOST_SETTLE_MS 50

/* Seven HC-SR04s answering the firmware's trigger lines. */
struct fil_sonar {
    uint16_t range_mm[ED_NUM_SENSORS]; /* what the world says now */
    avr_irq_t *echo[ED_NUM_SENSORS];
    avr_cycle_count_t trig_rise[ED_SLOTS];
    uint8_t busy;              /* bit i: an echo pulse of sensor i is scheduled or high */
    uint8_t trig_high;         /* bit s: slot s's trigger line is high */
    uint8_t driven[3];         /* per port B, C, D: echo lines a module drives */
    uint8_t level[3];          /* ... and the levels they drive */
    uint32_t pings;            /* accepted trigger pulses */
    uint32_t short_triggers;   /* trigger pulses under 10 us, ignored as a module would */
};

/* Duty and direction read back from one motor channel's PWM and DIR pins. */
struct fil_meter {
    avr_cycle_count_t last_edge, prev_rise, last_rise, last_fall, seg_start;
    uint8_t level, reverse, have_cycle;
    double duty;       /* [permille] 0..1000, of the last PWM cycle or constant level */
    double last_cycle; /* [permille] duty of the last complete cycle */
    double integral;   /* [cycles] signed high time since the period started */
};

/* The pty that stands for the USB serial port, and the bytes crossing it. */
struct fil_link {
    int master;
    char path[256];      /* what the announcement names */
    char symlink[256];   /* --link PATH, removed at exit; empty if none */
    int host;            /* a host has the pty open */
    long settled_ms;     /* [wall ms] it hears the device from then on */
    int joined;          /* forwarding: the host gets the device's bytes from a frame start on */
    int xon;             /* the AVR UART's input FIFO has room */
    avr_irq_t *uart_in;
    uint8_t rxq[8192];   /* host -> AVR, not yet in the UART */
    size_t rxq_head, rxq_len;
    uint8_t txq[8192];   /* AVR -> host, not yet written to the pty */
    size_t txq_len;
    /* --uart line: the host's bytes enter at the baud rate whether or not the
     * AVR read the ones before, into its 2-byte receive buffer; overruns lose them. */
    int line_rate;
    int pumping;         /* the byte clock is running */
    void *uart;          /* simavr's avr_uart_t of UART0 */
    uint32_t overrun_bytes;
    /* The AVR's frame being sent, watched to report it (F records). */
    uint8_t frame[ED_MAX_ENCODED_BYTES];
    uint8_t frame_len, frame_over, frame_heard;
    int sensor_frame_sent; /* a SENSOR_RANGES frame a host heard just ended */
    uint8_t last_sensor_seq;
    struct ed_decoder host_rx; /* the host's bytes, judged as the firmware will (C, X records) */
    struct ed_decoder host_peek; /* the same bytes as read from the pty, ahead of the UART */
    int answered; /* lockstep: a MOTOR_COMMAND answering the last sensor frame was read */
};

/* Timer1's 16-bit registers through the AVR's one TEMP byte (fil_timer1.c). */
struct fil_timer16 {
    uint8_t temp;            /* the shared high byte */
    uint8_t written_high[4]; /* what the firmware stored in each register's high byte */
    int probe_sensor;        /* >= 0: an echo edge of this sensor at the next OCR1x high store */
    uint32_t torn;           /* writes committed with a TEMP another access overwrote */
};

struct fil {
    avr_t *avr;
    struct fil_sonar sonar;
    struct fil_meter meter[2]; /* 0 left, 1 right */
    struct fil_link link;
    struct fil_timer16 timer16;
    avr_cycle_count_t period_end;
    int period_done;
    uint32_t resets;
    double printed[2]; /* last M record */
};

/* fil_parts.c: the motor meter */
void fil_parts_attach(struct fil *f);
void fil_parts_reset(struct fil *f);
void fil_meter_period(struct fil *f, avr_cycle_count_t now, double now_permille[2],
                      double mean_permille[2]);

/* fil_sonar.c: the HC-SR04s and their echo lines */
void fil_sonar_attach(struct fil *f);
void fil_sonar_reset(struct fil *f);
/* The world's seven ranges [mm or FIL_RANGE_*] from now on. */
void fil_sonar_set(struct fil *f, const uint16_t range_mm[ED_NUM_SENSORS]);
/* A module drives its line to level now (or nothing is on it: see the file). */
void fil_sonar_line(struct fil *f, uint8_t sensor, uint8_t level);

/* fil_timer1.c: Timer1 as the datasheet has it (mode 14, the TEMP byte) */
void fil_timer1_attach(struct fil *f);

/* fil_link.c */
long fil_now_ms(void);
int fil_link_open(struct fil *f, const char *symlink_path);
void fil_link_attach(struct fil *f, int line_rate);
void fil_link_reset(struct fil *f);
/* Read what the host sent (queued for the UART); updates presence.
 * Returns 1 once a MOTOR_COMMAND answering the last SENSOR_RANGES frame
 * (its answers_seq that frame's seq) has been read. */
int fil_link_poll(struct fil *f);
/* 1 while a host has the pty open and has settled: it hears the device. */
int fil_link_hears(struct fil *f);
void fil_link_push(struct fil *f);
void fil_link_flush(struct fil *f);
/* Read the host's bytes, waiting up to timeout_ms of wall time (0: not at
 * all) until they hold the answer to the last sensor frame. Returns 1 if
 * they do. Other frames (a STOP of the host's watchdog, a heartbeat) are
 * read and queued but do not end the wait. */
int fil_link_wait_frame(struct fil *f, int timeout_ms);
/* Wait up to timeout_ms of wall time until a host hears (present 1) or
 * until none has the pty open (present 0); returns whether that came. */
int fil_link_wait_host(struct fil *f, int present, int timeout_ms);
void fil_link_close(struct fil *f);

/* fil_wire.c: what crosses the UART, as records. */
void fil_wire_from_avr(struct fil *f, uint8_t byte);
void fil_wire_to_avr(struct fil *f, uint8_t byte);
void fil_wire_presence(struct fil *f, int hears);

#endif
