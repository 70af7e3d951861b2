/*
 * Device logic of the echodrive car controller (see device.h).
 * Portable C99 on top of board.h; no AVR headers.
 */
#include "device.h"

#include <string.h>

#include "board.h"
#include "board_config.h"

#if ED_REVERSE_DEAD_TIME_MS < 50 || ED_REVERSE_DEAD_TIME_MS > 100
#error "ED_REVERSE_DEAD_TIME_MS must be 50..100 ms"
#endif
#if ED_MAX_HELD_SWEEPS > ED_MAX_HELD_SWEEPS_LIMIT
#error "ED_MAX_HELD_SWEEPS must fit DEVICE_STATUS's 4-bit max_held_sweeps"
#endif
#define REVERSE_DEAD_TIME_US (ED_REVERSE_DEAD_TIME_MS * 1000UL)

static const uint32_t slot_offset_us[ED_SLOTS] = ED_SLOT_OFFSETS_US;
static const uint8_t slot_sensors[ED_SLOTS] = ED_SLOT_SENSORS;

/* Signed difference a - b of two wrapping [us] clocks. */
static int32_t since(uint32_t now, uint32_t then)
{
    return (int32_t)(now - then);
}

static uint8_t send(struct ed_device *d, const struct ed_message *m)
{
    uint8_t frame[ED_MAX_FRAME_BYTES];
    size_t n = ed_encode(m, frame, sizeof frame);
    if (n == 0 || !board_uart_write(frame, (uint8_t)n)) {
        d->frames_not_queued++;
        return 0;
    }
    return 1;
}

static uint16_t saturate16(uint32_t v)
{
    return v > 0xFFFFu ? 0xFFFFu : (uint16_t)v;
}

static void send_status(struct ed_device *d)
{
    struct ed_message m;
    const uint32_t *rejects = d->rx.stats.rejects;
    uint32_t motions = rejects[ED_REJECT_MOTION];
    m.type = ED_DEVICE_STATUS;
    m.seq = d->status_seq;
    m.u.status.firmware_version = ED_FIRMWARE_VERSION;
    m.u.status.fault_flags = d->latched_faults;
    if (d->watchdog == ED_WD_TRIPPED)
        m.u.status.fault_flags |= ED_FAULT_WATCHDOG_TRIPPED;
    if (d->sensor_fault)
        m.u.status.fault_flags |= ED_FAULT_SENSOR;
    m.u.status.crc_errors = saturate16(rejects[ED_REJECT_CRC]);
    /* As the emulator: every other dropped frame counts as a framing error. */
    m.u.status.framing_errors =
        saturate16(ed_decoder_dropped(&d->rx) - rejects[ED_REJECT_CRC] - motions);
    m.u.status.commands_received = d->commands_received;
    m.u.status.watchdog = d->watchdog;
    m.u.status.reset_cause = d->reset_cause;
    m.u.status.max_held_sweeps = ED_MAX_HELD_SWEEPS;
    m.u.status.unknown_motions = motions > 0xFFu ? 0xFFu : (uint8_t)motions;
    if (send(d, &m)) {
        d->status_seq++;
        d->latched_faults = 0; /* latched faults are reported once */
    }
}

/* -- motors: the commanded duty, through 0 for a reversal ---------------------- */

static int8_t sign_of(int16_t permille)
{
    return permille > 0 ? 1 : (permille < 0 ? -1 : 0);
}

/* Bring the pins to the commanded duties: at once, except that a channel
 * changing direction stays at 0 until it has been there REVERSE_DEAD_TIME_US. */
static void drive_motors(struct ed_device *d, uint32_t now)
{
    uint8_t changed = 0;
    for (uint8_t ch = 0; ch < 2; ch++) {
        if (d->out[ch] == 0 && d->last_sign[ch] != 0 &&
            since(now, d->zero_since_us[ch]) >= (int32_t)REVERSE_DEAD_TIME_US)
            d->last_sign[ch] = 0; /* at 0 long enough: either direction may follow */
        int16_t out = d->target[ch];
        int8_t s = sign_of(out);
        if (s != 0 && d->last_sign[ch] != 0 && s != d->last_sign[ch])
            out = 0; /* reversing: through 0 first */
        if (out == d->out[ch])
            continue;
        if (out == 0)
            d->zero_since_us[ch] = now;
        else
            d->last_sign[ch] = sign_of(out);
        d->out[ch] = out;
        changed = 1;
    }
    if (changed)
        board_motors(d->out[0], d->out[1]);
}

static void set_motors(struct ed_device *d, int16_t left, int16_t right, uint32_t now)
{
    d->target[0] = left;
    d->target[1] = right;
    drive_motors(d, now);
}

void ed_device_init(struct ed_device *d, uint32_t now_us, uint8_t reset_flags)
{
    static const uint8_t flush = 0x00;
    memset(d, 0, sizeof *d);
    ed_decoder_init(&d->rx);
    d->watchdog = ED_WD_DISARMED; /* after any reset: no motion until a STOP */
    d->reset_cause = reset_flags & ED_RESET_MASK;
    d->sweep_start_us = now_us;
    if (reset_flags & ED_RESET_BROWNOUT)
        d->latched_faults |= ED_FAULT_BROWNOUT;
    board_motors(0, 0);
    /* The greeting: a delimiter ends whatever the line carried before the
     * (re)start, then who we are. A host that opens the port later hears
     * the status of the next second. */
    board_uart_write(&flush, 1);
    send_status(d);
    d->status_due_us = now_us + ED_STATUS_PERIOD_US;
}

/* -- commands ----------------------------------------------------------------- */

static void feed_watchdog(struct ed_device *d, uint32_t now)
{
    d->last_command_us = now;
    d->fed = 1;
    board_led(1);
    if (d->watchdog != ED_WD_ARMED) {
        d->watchdog = ED_WD_ARMED;
        send_status(d); /* tell the host the watchdog is armed (again) */
    }
}

static void handle_command(struct ed_device *d, const struct ed_message *m, uint32_t now)
{
    const struct ed_motor_command *c = &m->u.motor;
    d->commands_received++;
    if (c->action != ED_STOP) {
        uint8_t age = (uint8_t)(d->last_sent_seq - c->answers_seq);
        uint8_t repeat = d->command_seen && m->seq == d->last_command_seq;
        if (d->watchdog == ED_WD_DISARMED || !d->sent_any || age > ED_MAX_ANSWER_AGE || repeat) {
            d->commands_ignored++;
            return;
        }
        set_motors(d, c->left_permille, c->right_permille, now);
    } else {
        /* STOP is applied whatever its seq or answers_seq, means 0 duty, and arms. */
        set_motors(d, 0, 0, now);
    }
    d->command_seen = 1;
    d->last_command_seq = m->seq;
    feed_watchdog(d, now);
}

static void handle(struct ed_device *d, const struct ed_message *m, uint32_t now)
{
    if (m->type == ED_MOTOR_COMMAND) {
        handle_command(d, m, now);
    } else if (m->type == ED_HEARTBEAT) {
#ifdef ECHODRIVE_TEST_STALL
        if (m->u.heartbeat.uptime_ms == ED_TEST_STALL_MAGIC)
            for (volatile uint8_t forever = 1; forever;) {
            }
        if (m->u.heartbeat.uptime_ms == ED_TEST_BLOCK_MAGIC)
            board_test_block_interrupts(ED_TEST_BLOCK_US);
#endif
    }
    /* SENSOR_RANGES or DEVICE_STATUS from the host mean nothing here. */
}

static void drain_rx(struct ed_device *d, uint32_t now)
{
    uint8_t chunk[16];
    uint8_t n;
    struct ed_message m;
    while ((n = board_uart_read(chunk, sizeof chunk)) != 0)
        for (uint8_t i = 0; i < n; i++)
            if (ed_decoder_feed(&d->rx, chunk[i], &m))
                handle(d, &m, now);
    if (board_take_rx_overflow())
        d->latched_faults |= ED_FAULT_RX_OVERFLOW;
}

/* -- sensors ---------------------------------------------------------------------- */

void ed_range_from_echo(uint32_t width_us, uint16_t *mm, uint8_t *status)
{
    if (width_us >= ED_NO_ECHO_US) {
        *mm = ED_NO_ECHO_MM;
        *status = ED_STATUS_NO_ECHO;
        return;
    }
    uint16_t cm = (uint16_t)((uint16_t)width_us / (uint16_t)ED_US_PER_CM);
    uint16_t v = (uint16_t)(cm * 10u); /* mm = 10 * cm */
    *mm = v < ED_MIN_RANGE_MM ? (uint16_t)ED_MIN_RANGE_MM : v;       /* blind zone */
    *status = 0;
}

static void resolve(struct ed_device *d, uint8_t i, uint16_t mm, uint8_t status)
{
    uint8_t bit = (uint8_t)(1u << i);
    d->sweep.ranges_mm[i] = mm;
    d->sweep.status[i] = status;
    d->measuring &= (uint8_t)~bit;
    d->echo_high &= (uint8_t)~bit;
    d->resolved |= bit;
}

/* An echo was measured: the reading, and the one a later miss may repeat. */
static void measured(struct ed_device *d, uint8_t i, uint16_t mm, uint8_t status)
{
    d->good_mm[i] = mm;
    d->good_status[i] = status;
    d->held[i] = 0;
    d->have_good |= (uint8_t)(1u << i);
    resolve(d, i, mm, status);
}

/* This sweep's ping of sensor i missed: the last good reading with HELD,
 * ED_MAX_HELD_SWEEPS times in a row at most; then TIMEOUT until an echo
 * is measured again. */
static void missed(struct ed_device *d, uint8_t i)
{
    uint8_t bit = (uint8_t)(1u << i);
    if ((d->have_good & bit) && d->held[i] < ED_MAX_HELD_SWEEPS) {
        d->held[i]++;
        resolve(d, i, d->good_mm[i], (uint8_t)(d->good_status[i] | ED_STATUS_HELD));
        return;
    }
    d->have_good &= (uint8_t)~bit;
    resolve(d, i, ED_NO_ECHO_MM, ED_STATUS_NO_ECHO | ED_STATUS_TIMEOUT);
}

static void fire_slot(struct ed_device *d, uint8_t slot, uint32_t now)
{
    uint8_t mask = slot_sensors[slot];
    uint8_t stuck = board_echo_levels() & mask;
    board_echo_arm(mask);
    for (uint8_t i = 0; i < ED_NUM_SENSORS; i++) {
        uint8_t bit = (uint8_t)(1u << i);
        if (!(mask & bit))
            continue;
        if (stuck & bit) { /* the line is still high: busy, unplugged or broken */
            missed(d, i);
            continue;
        }
        d->fire_us[i] = now;
        d->measuring |= bit;
    }
    if (mask & ~stuck)
        board_trigger(slot);
}

static void update_echoes(struct ed_device *d, uint32_t now)
{
    for (uint8_t i = 0; i < ED_NUM_SENSORS; i++) {
        uint8_t bit = (uint8_t)(1u << i);
        uint32_t rise, fall;
        uint16_t mm;
        uint8_t st;
        if (!(d->measuring & bit))
            continue;
        uint8_t ev = board_echo_take(i, &rise, &fall);
        if (!(d->echo_high & bit)) {
            if (ev & ED_ECHO_ROSE) {
                d->rise_us[i] = rise;
                d->echo_high |= bit;
            } else if (since(now, d->fire_us[i]) > (int32_t)ED_ECHO_RISE_TIMEOUT_US) {
                missed(d, i);
                continue;
            }
        }
        if (!(d->echo_high & bit))
            continue;
        if (ev & ED_ECHO_FELL) {
            ed_range_from_echo(fall - d->rise_us[i], &mm, &st);
            measured(d, i, mm, st);
        } else if (since(now, d->rise_us[i]) >= (int32_t)ED_NO_ECHO_US) {
            measured(d, i, ED_NO_ECHO_MM, ED_STATUS_NO_ECHO);
        }
    }
}

static void send_sweep(struct ed_device *d, uint32_t now)
{
    struct ed_message m;
    /* A ping still unresolved at the end of its sweep has missed. */
    for (uint8_t i = 0; i < ED_NUM_SENSORS; i++)
        if (!(d->resolved & (1u << i)))
            missed(d, i);
    d->sensor_fault = 0;
    for (uint8_t i = 0; i < ED_NUM_SENSORS; i++)
        if (d->sweep.status[i] & ED_STATUS_TIMEOUT)
            d->sensor_fault = 1;
    d->resolved = 0;
    d->sweep_sent = 1;
    m.type = ED_SENSOR_RANGES;
    m.seq = d->sensor_seq;
    m.u.sensor = d->sweep;
    m.u.sensor.device_time_us = now;
    if (send(d, &m)) {
        d->last_sent_seq = d->sensor_seq++;
        d->sent_any = 1;
    }
}

static void run_schedule(struct ed_device *d, uint32_t now)
{
    if (since(now, d->sweep_start_us) >= (int32_t)ED_SWEEP_US) {
        if (d->next_slot == ED_SLOTS && !d->sweep_sent)
            send_sweep(d, now); /* late pings: sent with what is there */
        d->sweep_start_us += ED_SWEEP_US;
        if (since(now, d->sweep_start_us) >= (int32_t)ED_SWEEP_US)
            d->sweep_start_us = now; /* fell behind: start afresh */
        d->next_slot = 0;
        d->resolved = 0;
        d->sweep_sent = 0;
    }
    while (d->next_slot < ED_SLOTS &&
           since(now, d->sweep_start_us) >= (int32_t)slot_offset_us[d->next_slot]) {
        fire_slot(d, d->next_slot, now);
        d->next_slot++;
    }
    if (d->next_slot == ED_SLOTS && !d->sweep_sent && d->resolved == ED_ALL_SENSORS)
        send_sweep(d, now);
}

/* -- main-loop step ------------------------------------------------------------------ */

static void check_watchdog(struct ed_device *d, uint32_t now)
{
    if (d->watchdog != ED_WD_ARMED || !d->fed)
        return; /* motors are already stopped at boot and after a trip */
    if (since(now, d->last_command_us) >= (int32_t)ED_WATCHDOG_US) {
        d->watchdog = ED_WD_TRIPPED;
        set_motors(d, 0, 0, now);
        board_led(0);
        send_status(d);
    }
}

void ed_device_poll(struct ed_device *d)
{
    uint32_t now = board_micros();
    drain_rx(d, now);
    update_echoes(d, now);
    run_schedule(d, now);
    check_watchdog(d, now);
    drive_motors(d, now); /* a reversal waiting out its dead time */
    if (since(now, d->status_due_us) >= 0) {
        send_status(d);
        d->status_due_us += ED_STATUS_PERIOD_US;
        if (since(now, d->status_due_us) >= 0)
            d->status_due_us = now + ED_STATUS_PERIOD_US;
    }
}
