/*
 * Wire codec of the echodrive serial protocol (see codec.h, docs/protocol.md).
 * Portable C99; no AVR headers.
 */
#include "codec.h"

#include <string.h>

#define COBS_MAX_GROUP 254u /* longest run of non-zero bytes one code byte describes */

uint16_t ed_crc16(const uint8_t *data, size_t n)
{
    uint16_t crc = 0xFFFFu;
    while (n--) {
        crc ^= (uint16_t)((uint16_t)*data++ << 8);
        for (uint8_t i = 0; i < 8u; i++)
            crc = (crc & 0x8000u) ? (uint16_t)((crc << 1) ^ 0x1021u) : (uint16_t)(crc << 1);
    }
    return (uint16_t)(crc ^ 0xFFFFu);
}

size_t ed_cobs_encode(const uint8_t *data, size_t n, uint8_t *out, size_t cap)
{
    /* Reference encoding: each zero-separated piece becomes code = len + 1
     * and the piece; a full group of 254 bytes gets code 0xFF and implies no
     * zero, and data ending exactly on a full group gets no final code. */
    size_t o = 0, code_at = 0;
    uint8_t code = 1;
    if (cap == 0)
        return 0;
    out[o++] = 0; /* placeholder for the first code byte */
    for (size_t i = 0; i < n; i++) {
        if (data[i] == 0) {
            out[code_at] = code;
            if (o >= cap)
                return 0;
            code_at = o++;
            code = 1;
            continue;
        }
        if (o >= cap)
            return 0;
        out[o++] = data[i];
        if (++code == 0xFFu) {
            out[code_at] = code;
            if (i + 1 == n)
                return o; /* ends on a full group: no final code byte */
            if (o >= cap)
                return 0;
            code_at = o++;
            code = 1;
        }
    }
    out[code_at] = code;
    return o;
}

long ed_cobs_decode(const uint8_t *in, size_t n, uint8_t *out, size_t cap)
{
    /* The write position never passes the read position, so in == out works. */
    size_t i = 0, o = 0;
    if (n == 0)
        return -1;
    while (i < n) {
        uint8_t code = in[i++];
        if (code == 0 || (size_t)(code - 1u) > n - i)
            return -1;
        for (uint8_t k = 1; k < code; k++) {
            uint8_t b = in[i++];
            if (b == 0 || o >= cap)
                return -1;
            out[o++] = b;
        }
        if (code != 0xFFu && i < n) {
            if (o >= cap)
                return -1;
            out[o++] = 0;
        }
    }
    return (long)o;
}

uint8_t ed_payload_bytes(uint8_t type)
{
    switch (type) {
    case ED_SENSOR_RANGES: return 4u + 2u * ED_NUM_SENSORS + ED_NUM_SENSORS; /* 25 */
    case ED_MOTOR_COMMAND: return 6u;
    case ED_HEARTBEAT: return 4u;
    case ED_DEVICE_STATUS: return 16u;
    default: return 0u;
    }
}

static int range_ok(uint16_t mm)
{
    return mm == ED_NO_ECHO_MM || (mm >= ED_MIN_RANGE_MM && mm <= ED_MAX_RANGE_MM);
}

static int permille_ok(int16_t p)
{
    return p >= -ED_PERMILLE_MAX && p <= ED_PERMILLE_MAX;
}

enum ed_reject ed_check_values(const struct ed_message *m)
{
    switch (m->type) {
    case ED_SENSOR_RANGES:
        for (uint8_t i = 0; i < ED_NUM_SENSORS; i++) {
            uint16_t mm = m->u.sensor.ranges_mm[i];
            uint8_t st = m->u.sensor.status[i];
            if (!range_ok(mm) || (st & (uint8_t)~ED_STATUS_MASK))
                return ED_REJECT_VALUE;
            /* ED_NO_ECHO_MM and the NO_ECHO bit come together, each needs the other. */
            if (((st & ED_STATUS_NO_ECHO) != 0) != (mm == ED_NO_ECHO_MM))
                return ED_REJECT_VALUE;
        }
        return ED_OK;
    case ED_MOTOR_COMMAND:
        if (m->u.motor.action >= ED_MOTION_COUNT)
            return ED_REJECT_MOTION;
        if (!permille_ok(m->u.motor.left_permille) || !permille_ok(m->u.motor.right_permille))
            return ED_REJECT_VALUE;
        return ED_OK;
    case ED_HEARTBEAT:
        return ED_OK;
    case ED_DEVICE_STATUS:
        if ((m->u.status.fault_flags & (uint16_t)~ED_FAULT_MASK) ||
            m->u.status.watchdog > ED_WD_DISARMED ||
            (m->u.status.reset_cause & (uint8_t)~ED_RESET_MASK) ||
            m->u.status.max_held_sweeps > ED_MAX_HELD_SWEEPS_LIMIT)
            return ED_REJECT_VALUE;
        return ED_OK;
    default:
        return ED_REJECT_UNKNOWN_TYPE;
    }
}

static uint8_t *put16(uint8_t *p, uint16_t v)
{
    p[0] = (uint8_t)v;
    p[1] = (uint8_t)(v >> 8);
    return p + 2;
}

static uint8_t *put32(uint8_t *p, uint32_t v)
{
    p = put16(p, (uint16_t)v);
    return put16(p, (uint16_t)(v >> 16));
}

static uint16_t get16(const uint8_t *p)
{
    return (uint16_t)(p[0] | (uint16_t)p[1] << 8);
}

static uint32_t get32(const uint8_t *p)
{
    return get16(p) | (uint32_t)get16(p + 2) << 16;
}

/* Header and payload of m into body; returns their length. */
static size_t pack_body(const struct ed_message *m, uint8_t *body)
{
    uint8_t *p = body;
    *p++ = ED_PROTOCOL_VERSION;
    *p++ = m->type;
    *p++ = m->seq;
    switch (m->type) {
    case ED_SENSOR_RANGES:
        p = put32(p, m->u.sensor.device_time_us);
        for (uint8_t i = 0; i < ED_NUM_SENSORS; i++)
            p = put16(p, m->u.sensor.ranges_mm[i]);
        memcpy(p, m->u.sensor.status, ED_NUM_SENSORS);
        p += ED_NUM_SENSORS;
        break;
    case ED_MOTOR_COMMAND:
        *p++ = m->u.motor.action;
        *p++ = m->u.motor.answers_seq;
        p = put16(p, (uint16_t)m->u.motor.left_permille);
        p = put16(p, (uint16_t)m->u.motor.right_permille);
        break;
    case ED_HEARTBEAT:
        p = put32(p, m->u.heartbeat.uptime_ms);
        break;
    default: /* ED_DEVICE_STATUS; ed_check_values rejected anything else */
        p = put16(p, m->u.status.firmware_version);
        p = put16(p, m->u.status.fault_flags);
        p = put16(p, m->u.status.crc_errors);
        p = put16(p, m->u.status.framing_errors);
        p = put32(p, m->u.status.commands_received);
        *p++ = m->u.status.watchdog;
        *p++ = m->u.status.reset_cause;
        *p++ = m->u.status.max_held_sweeps;
        *p++ = m->u.status.unknown_motions;
        break;
    }
    return (size_t)(p - body);
}

size_t ed_encode(const struct ed_message *m, uint8_t *out, size_t cap)
{
    uint8_t body[ED_MAX_DECODED_BYTES];
    if (ed_check_values(m) != ED_OK)
        return 0;
    size_t n = pack_body(m, body);
    uint16_t crc = ed_crc16(body, n);
    body[n++] = (uint8_t)(crc >> 8);
    body[n++] = (uint8_t)crc;
    if (cap < 2)
        return 0;
    size_t len = ed_cobs_encode(body, n, out, cap - 1);
    if (len == 0)
        return 0;
    out[len++] = 0;
    return len;
}

static void unpack_payload(const uint8_t *p, struct ed_message *m)
{
    switch (m->type) {
    case ED_SENSOR_RANGES:
        m->u.sensor.device_time_us = get32(p);
        for (uint8_t i = 0; i < ED_NUM_SENSORS; i++)
            m->u.sensor.ranges_mm[i] = get16(p + 4 + 2 * i);
        memcpy(m->u.sensor.status, p + 4 + 2 * ED_NUM_SENSORS, ED_NUM_SENSORS);
        break;
    case ED_MOTOR_COMMAND:
        m->u.motor.action = p[0];
        m->u.motor.answers_seq = p[1];
        m->u.motor.left_permille = (int16_t)get16(p + 2);
        m->u.motor.right_permille = (int16_t)get16(p + 4);
        break;
    case ED_HEARTBEAT:
        m->u.heartbeat.uptime_ms = get32(p);
        break;
    default: /* ED_DEVICE_STATUS */
        m->u.status.firmware_version = get16(p);
        m->u.status.fault_flags = get16(p + 2);
        m->u.status.crc_errors = get16(p + 4);
        m->u.status.framing_errors = get16(p + 6);
        m->u.status.commands_received = get32(p + 8);
        m->u.status.watchdog = p[12];
        m->u.status.reset_cause = p[13];
        m->u.status.max_held_sweeps = p[14];
        m->u.status.unknown_motions = p[15];
        break;
    }
}

enum ed_reject ed_parse(const uint8_t *enc, size_t n, uint8_t *buf, struct ed_message *out)
{
    if (n > ED_MAX_ENCODED_BYTES)
        return ED_REJECT_OVERSIZE;
    long len = ed_cobs_decode(enc, n, buf, ED_MAX_ENCODED_BYTES);
    if (len < (long)(ED_HEADER_BYTES + ED_CRC_BYTES))
        return ED_REJECT_FRAMING;
    size_t body = (size_t)len - ED_CRC_BYTES;
    if (ed_crc16(buf, body) != (uint16_t)(buf[body] << 8 | buf[body + 1]))
        return ED_REJECT_CRC;
    if (buf[0] != ED_PROTOCOL_VERSION)
        return ED_REJECT_VERSION;
    uint8_t payload = ed_payload_bytes(buf[1]);
    if (payload == 0)
        return ED_REJECT_UNKNOWN_TYPE;
    if (body != ED_HEADER_BYTES + payload)
        return ED_REJECT_LENGTH;
    out->type = buf[1];
    out->seq = buf[2];
    unpack_payload(buf + ED_HEADER_BYTES, out);
    return ed_check_values(out);
}

void ed_decoder_init(struct ed_decoder *d)
{
    memset(d, 0, sizeof *d);
}

void ed_decoder_reset(struct ed_decoder *d)
{
    d->len = 0;
    d->discarding = 0;
    d->seq_seen = 0;
}

uint32_t ed_decoder_dropped(const struct ed_decoder *d)
{
    uint32_t n = 0;
    for (uint8_t r = 1; r < ED_REJECT_COUNT; r++)
        n += d->stats.rejects[r];
    return n;
}

static void count_reject(struct ed_decoder *d, enum ed_reject why, uint8_t bytes)
{
    d->stats.rejects[why]++;
    d->stats.bytes_discarded += bytes;
    d->last_reject = (uint8_t)why;
}

static void count_seq(struct ed_decoder *d, const struct ed_message *m)
{
    uint8_t t = (uint8_t)(m->type - 1u), bit = (uint8_t)(1u << t);
    if (d->seq_seen & bit) {
        uint8_t gap = (uint8_t)(m->seq - d->last_seq[t] - 1u);
        if (gap == 0xFFu)
            d->stats.seq_repeats++;
        else
            d->stats.seq_gaps_by_type[t] += gap;
    }
    d->seq_seen |= bit;
    d->last_seq[t] = m->seq;
}

int ed_decoder_feed(struct ed_decoder *d, uint8_t byte, struct ed_message *out)
{
    if (byte != 0) {
        if (d->discarding) {
            d->stats.bytes_discarded++;
        } else if (d->len < ED_MAX_ENCODED_BYTES) {
            d->buf[d->len++] = byte;
        } else { /* the 64th byte without a delimiter: drop the piece unbuffered */
            count_reject(d, ED_REJECT_OVERSIZE, (uint8_t)(d->len + 1u));
            d->discarding = 1;
            d->len = 0;
        }
        return 0;
    }
    if (d->discarding) { /* end of the oversize piece, already counted */
        d->discarding = 0;
        return 0;
    }
    if (d->len == 0)
        return 0; /* idle filler */
    uint8_t n = d->len;
    d->len = 0;
    enum ed_reject why = ed_parse(d->buf, n, d->buf, out);
    if (why != ED_OK) {
        count_reject(d, why, n);
        return 0;
    }
    count_seq(d, out);
    d->stats.frames_ok++;
    return 1;
}
