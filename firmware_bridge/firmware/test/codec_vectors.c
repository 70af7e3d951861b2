/*
 * Host test driver of the firmware codec (src/codec.c). Reads one command
 * per line on stdin and answers one line per command on stdout (a stream
 * answers one line per message, a stats line and "end"), so a test can feed
 * it every vector of test_vectors.json:
 *
 *   crc HEX                -> crc XXXX
 *   cobs_encode HEX        -> HEX
 *   cobs_decode HEX        -> HEX | invalid
 *   encode TYPE k=v ...    -> frame HEX (delimiter included) | refused
 *   decode HEX             -> TYPE k=v ... | reject REASON   (one wire frame)
 *   stream HEX             -> TYPE k=v ... per message, stats k=v ..., end
 *
 * Messages print as TYPE seq=N field=value ..., lists comma-separated, field
 * names as in echodrive's Python messages.
 */
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "codec.h"

#define LINE_MAX_CHARS 8192
#define DATA_MAX 4096

static const char *const type_names[] = {"?", "SENSOR_RANGES", "MOTOR_COMMAND", "HEARTBEAT",
                                         "DEVICE_STATUS"};
static const char *const reject_names[ED_REJECT_COUNT] = {
    "ok", "oversize", "framing", "crc", "version", "unknown_type", "length", "value", "motion"};

static long from_hex(const char *hex, uint8_t *out, size_t cap)
{
    size_t n = strlen(hex);
    if (n % 2 || n / 2 > cap)
        return -1;
    for (size_t i = 0; i < n / 2; i++) {
        unsigned v;
        if (sscanf(hex + 2 * i, "%2x", &v) != 1)
            return -1;
        out[i] = (uint8_t)v;
    }
    return (long)(n / 2);
}

static void print_hex(const uint8_t *p, size_t n)
{
    for (size_t i = 0; i < n; i++)
        printf("%02x", p[i]);
}

static void print_list16(const char *name, const uint16_t *v)
{
    printf(" %s=", name);
    for (unsigned i = 0; i < ED_NUM_SENSORS; i++)
        printf(i ? ",%u" : "%u", (unsigned)v[i]);
}

static void print_list8(const char *name, const uint8_t *v)
{
    printf(" %s=", name);
    for (unsigned i = 0; i < ED_NUM_SENSORS; i++)
        printf(i ? ",%u" : "%u", (unsigned)v[i]);
}

static void print_message(const struct ed_message *m)
{
    printf("%s seq=%u", type_names[m->type], (unsigned)m->seq);
    switch (m->type) {
    case ED_SENSOR_RANGES:
        printf(" device_time_us=%lu", (unsigned long)m->u.sensor.device_time_us);
        print_list16("ranges_mm", m->u.sensor.ranges_mm);
        print_list8("status", m->u.sensor.status);
        break;
    case ED_MOTOR_COMMAND:
        printf(" action=%u answers_seq=%u left_permille=%d right_permille=%d",
               (unsigned)m->u.motor.action, (unsigned)m->u.motor.answers_seq,
               (int)m->u.motor.left_permille, (int)m->u.motor.right_permille);
        break;
    case ED_HEARTBEAT:
        printf(" uptime_ms=%lu", (unsigned long)m->u.heartbeat.uptime_ms);
        break;
    default:
        printf(" firmware_version=%u fault_flags=%u crc_errors=%u framing_errors=%u "
               "commands_received=%lu watchdog=%u reset_cause=%u max_held_sweeps=%u "
               "unknown_motions=%u",
               (unsigned)m->u.status.firmware_version, (unsigned)m->u.status.fault_flags,
               (unsigned)m->u.status.crc_errors, (unsigned)m->u.status.framing_errors,
               (unsigned long)m->u.status.commands_received, (unsigned)m->u.status.watchdog,
               (unsigned)m->u.status.reset_cause, (unsigned)m->u.status.max_held_sweeps,
               (unsigned)m->u.status.unknown_motions);
        break;
    }
    printf("\n");
}

/* Parse "v" or "v,v,..." into n numbers in lo..hi; 0 if it does not fit. */
static int numbers(const char *text, long long *out, unsigned n, long long lo, long long hi)
{
    char *end;
    for (unsigned i = 0; i < n; i++) {
        out[i] = strtoll(text, &end, 10);
        if (end == text || out[i] < lo || out[i] > hi)
            return 0;
        text = end;
        if (i + 1 < n) {
            if (*text != ',')
                return 0;
            text++;
        }
    }
    return *text == '\0';
}

/* Set one field of m from "key=value"; 0 if unknown or out of the C type. */
static int set_field(struct ed_message *m, const char *key, const char *value)
{
    long long v[ED_NUM_SENSORS];
#define ONE(name, lo, hi, dst)                                    \
    if (strcmp(key, name) == 0) {                                 \
        if (!numbers(value, v, 1, lo, hi))                        \
            return 0;                                             \
        dst = v[0];                                               \
        return 1;                                                 \
    }
    ONE("seq", 0, 0xFF, m->seq);
    switch (m->type) {
    case ED_SENSOR_RANGES:
        ONE("device_time_us", 0, 0xFFFFFFFFLL, m->u.sensor.device_time_us);
        if (strcmp(key, "ranges_mm") == 0 || strcmp(key, "status") == 0) {
            int ranges = key[0] == 'r';
            if (!numbers(value, v, ED_NUM_SENSORS, 0, ranges ? 0xFFFF : 0xFF))
                return 0;
            for (unsigned i = 0; i < ED_NUM_SENSORS; i++) {
                if (ranges)
                    m->u.sensor.ranges_mm[i] = (uint16_t)v[i];
                else
                    m->u.sensor.status[i] = (uint8_t)v[i];
            }
            return 1;
        }
        break;
    case ED_MOTOR_COMMAND:
        ONE("action", 0, 0xFF, m->u.motor.action);
        ONE("answers_seq", 0, 0xFF, m->u.motor.answers_seq);
        ONE("left_permille", -0x8000, 0x7FFF, m->u.motor.left_permille);
        ONE("right_permille", -0x8000, 0x7FFF, m->u.motor.right_permille);
        break;
    case ED_HEARTBEAT:
        ONE("uptime_ms", 0, 0xFFFFFFFFLL, m->u.heartbeat.uptime_ms);
        break;
    default:
        ONE("firmware_version", 0, 0xFFFF, m->u.status.firmware_version);
        ONE("fault_flags", 0, 0xFFFF, m->u.status.fault_flags);
        ONE("crc_errors", 0, 0xFFFF, m->u.status.crc_errors);
        ONE("framing_errors", 0, 0xFFFF, m->u.status.framing_errors);
        ONE("commands_received", 0, 0xFFFFFFFFLL, m->u.status.commands_received);
        ONE("watchdog", 0, 0xFF, m->u.status.watchdog);
        ONE("reset_cause", 0, 0xFF, m->u.status.reset_cause);
        ONE("max_held_sweeps", 0, 0xFF, m->u.status.max_held_sweeps);
        ONE("unknown_motions", 0, 0xFF, m->u.status.unknown_motions);
        break;
    }
#undef ONE
    return 0;
}

static void cmd_encode(char *args)
{
    struct ed_message m;
    uint8_t frame[ED_MAX_FRAME_BYTES];
    char *tok = strtok(args, " ");
    memset(&m, 0, sizeof m);
    for (uint8_t t = ED_SENSOR_RANGES; tok && t <= ED_DEVICE_STATUS; t++)
        if (strcmp(tok, type_names[t]) == 0)
            m.type = t;
    if (m.type == 0) {
        printf("refused\n");
        return;
    }
    while ((tok = strtok(NULL, " ")) != NULL) {
        char *eq = strchr(tok, '=');
        if (!eq) {
            printf("refused\n");
            return;
        }
        *eq = '\0';
        if (!set_field(&m, tok, eq + 1)) {
            printf("refused\n");
            return;
        }
    }
    size_t n = ed_encode(&m, frame, sizeof frame);
    if (n == 0) {
        printf("refused\n");
        return;
    }
    print_hex(frame, n);
    printf("\n");
}

static void cmd_decode(const uint8_t *data, long n)
{
    struct ed_message m;
    uint8_t scratch[ED_MAX_ENCODED_BYTES];
    if (n > 0 && data[n - 1] == 0)
        n--; /* the trailing delimiter is optional, as in decode_frame() */
    enum ed_reject why = ed_parse(data, (size_t)n, scratch, &m);
    if (why != ED_OK)
        printf("reject %s\n", reject_names[why]);
    else
        print_message(&m);
}

static void cmd_stream(const uint8_t *data, long n)
{
    static struct ed_decoder d;
    struct ed_message m;
    const struct ed_decoder_stats *s = &d.stats;
    uint32_t gaps = 0;
    ed_decoder_init(&d);
    for (long i = 0; i < n; i++)
        if (ed_decoder_feed(&d, data[i], &m))
            print_message(&m);
    for (unsigned t = 0; t < 4; t++)
        gaps += s->seq_gaps_by_type[t];
    printf("stats frames_ok=%lu framing_errors=%lu crc_errors=%lu bad_versions=%lu "
           "unknown_types=%lu bad_lengths=%lu unknown_motions=%lu bad_values=%lu "
           "oversize_frames=%lu seq_gaps=%lu seq_repeats=%lu bytes_discarded=%lu "
           "buffered_bytes=%u seq_gaps_by_type=",
           (unsigned long)s->frames_ok, (unsigned long)s->rejects[ED_REJECT_FRAMING],
           (unsigned long)s->rejects[ED_REJECT_CRC], (unsigned long)s->rejects[ED_REJECT_VERSION],
           (unsigned long)s->rejects[ED_REJECT_UNKNOWN_TYPE],
           (unsigned long)s->rejects[ED_REJECT_LENGTH], (unsigned long)s->rejects[ED_REJECT_MOTION],
           (unsigned long)s->rejects[ED_REJECT_VALUE],
           (unsigned long)s->rejects[ED_REJECT_OVERSIZE], (unsigned long)gaps,
           (unsigned long)s->seq_repeats, (unsigned long)s->bytes_discarded, (unsigned)d.len);
    const char *sep = "";
    for (unsigned t = 0; t < 4; t++)
        if (s->seq_gaps_by_type[t]) {
            printf("%s%s:%lu", sep, type_names[t + 1], (unsigned long)s->seq_gaps_by_type[t]);
            sep = ",";
        }
    printf("\nend\n");
}

int main(void)
{
    static char line[LINE_MAX_CHARS];
    static uint8_t data[DATA_MAX], out[DATA_MAX];
    while (fgets(line, sizeof line, stdin)) {
        line[strcspn(line, "\r\n")] = '\0';
        char *arg = strchr(line, ' ');
        arg = arg ? (*arg = '\0', arg + 1) : line + strlen(line);
        if (strcmp(line, "encode") == 0) {
            cmd_encode(arg);
            fflush(stdout);
            continue;
        }
        long n = from_hex(arg, data, sizeof data);
        if (n < 0) {
            printf("error bad hex\n");
        } else if (strcmp(line, "crc") == 0) {
            printf("crc %04x\n", (unsigned)ed_crc16(data, (size_t)n));
        } else if (strcmp(line, "cobs_encode") == 0) {
            size_t k = ed_cobs_encode(data, (size_t)n, out, sizeof out);
            print_hex(out, k);
            printf("\n");
        } else if (strcmp(line, "cobs_decode") == 0) {
            long k = ed_cobs_decode(data, (size_t)n, out, sizeof out);
            if (k < 0)
                printf("invalid\n");
            else {
                print_hex(out, (size_t)k);
                printf("\n");
            }
        } else if (strcmp(line, "decode") == 0) {
            cmd_decode(data, n);
        } else if (strcmp(line, "stream") == 0) {
            cmd_stream(data, n);
        } else {
            printf("error unknown command %s\n", line);
        }
        fflush(stdout);
    }
    return 0;
}
