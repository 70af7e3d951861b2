/*
 * What crosses the AVR's UART, reported to the world as records:
 *
 *   F t_us type seq heard [watchdog fault_flags crc_errors framing_errors commands
 *                          reset_cause max_held_sweeps unknown_motions]
 *       a frame the firmware sent (its delimiter left the UART); heard: 1 if
 *       a host got all of it; DEVICE_STATUS frames carry their fields
 *   C t_us type seq [action answers_seq left right | uptime_ms]
 *       a valid frame of the host went into the UART (the firmware has it
 *       one frame's wire time later), judged by the firmware's own codec on
 *       the same bytes, so these records are what the firmware receives
 *   X t_us reason   a frame of the host the codec drops (enum ed_reject)
 *   P t_us hears    a host began (1) or stopped (0) hearing the device
 *
 * t_us is AVR time [us] since reset 0.
 */
#include <stdio.h>

#include "fil.h"

static unsigned long long now_us(struct fil *f)
{
    return (unsigned long long)(f->avr->cycle / FIL_CYCLES_PER_US);
}

static void report_frame(struct fil *f)
{
    struct fil_link *l = &f->link;
    struct ed_message m;
    uint8_t scratch[ED_MAX_ENCODED_BYTES];
    if (ed_parse(l->frame, l->frame_len, scratch, &m) != ED_OK) {
        fprintf(stderr, "fil: the firmware sent a frame its own codec rejects\n");
        return;
    }
    int heard = l->frame_heard && l->joined;
    printf("F %llu %u %u %d", now_us(f), (unsigned)m.type, (unsigned)m.seq, heard);
    if (m.type == ED_DEVICE_STATUS) {
        const struct ed_device_status *s = &m.u.status;
        printf(" %u %u %u %u %lu %u %u %u", (unsigned)s->watchdog, (unsigned)s->fault_flags,
               (unsigned)s->crc_errors, (unsigned)s->framing_errors,
               (unsigned long)s->commands_received, (unsigned)s->reset_cause,
               (unsigned)s->max_held_sweeps, (unsigned)s->unknown_motions);
    }
    printf("\n");
    if (m.type == ED_SENSOR_RANGES && heard) {
        l->sensor_frame_sent = 1; /* lockstep: the host may answer it now */
        l->last_sensor_seq = m.seq;
        l->answered = 0;
    }
}

void fil_wire_from_avr(struct fil *f, uint8_t byte)
{
    struct fil_link *l = &f->link;
    if (byte != 0) {
        if (l->frame_len == 0 && !l->frame_over)
            l->frame_heard = (uint8_t)l->joined; /* the host gets this frame from its start */
        if (l->frame_len < sizeof l->frame)
            l->frame[l->frame_len++] = byte;
        else
            l->frame_over = 1;
        return;
    }
    if (l->frame_len && !l->frame_over)
        report_frame(f);
    l->frame_len = 0;
    l->frame_over = 0;
}

void fil_wire_to_avr(struct fil *f, uint8_t byte)
{
    struct fil_link *l = &f->link;
    struct ed_message m;
    uint32_t dropped = ed_decoder_dropped(&l->host_rx);
    if (ed_decoder_feed(&l->host_rx, byte, &m)) {
        printf("C %llu %u %u", now_us(f), (unsigned)m.type, (unsigned)m.seq);
        if (m.type == ED_MOTOR_COMMAND)
            printf(" %u %u %d %d", (unsigned)m.u.motor.action, (unsigned)m.u.motor.answers_seq,
                   (int)m.u.motor.left_permille, (int)m.u.motor.right_permille);
        else if (m.type == ED_HEARTBEAT)
            printf(" %lu", (unsigned long)m.u.heartbeat.uptime_ms);
        printf("\n");
    } else if (ed_decoder_dropped(&l->host_rx) != dropped) {
        printf("X %llu %u\n", now_us(f), (unsigned)l->host_rx.last_reject);
    }
}

void fil_wire_presence(struct fil *f, int hears)
{
    printf("P %llu %d\n", now_us(f), hears);
}
