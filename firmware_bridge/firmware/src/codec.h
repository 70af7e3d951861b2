/*
 * Wire codec of the echodrive serial protocol, version 2 (docs/protocol.md).
 *
 * A frame on the wire is COBS(version | type | seq | payload | crc_hi | crc_lo)
 * followed by one 0x00. The CRC is CRC-16/GENIBUS over header and payload,
 * high byte first; payload fields are little-endian. The value checks are
 * those of the Python codec: a frame that fails any of them is dropped and
 * counted under the first check it fails (docs/protocol.md, "Receiving:
 * checks and counters").
 *
 * Portable C99: no AVR headers, no dynamic memory. The same file is built
 * for the ATmega328P and, in the tests, for the host.
 */
#ifndef ECHODRIVE_CODEC_H
#define ECHODRIVE_CODEC_H

#include <stddef.h>
#include <stdint.h>

#define ED_PROTOCOL_VERSION 2u
#define ED_NUM_SENSORS 7u
#define ED_HEADER_BYTES 3u /* version, type, seq */
#define ED_CRC_BYTES 2u
/* Largest frame on the wire, COBS byte and delimiter included [bytes]. */
#define ED_MAX_FRAME_BYTES 64u
/* Largest COBS-encoded frame between two delimiters [bytes]. */
#define ED_MAX_ENCODED_BYTES (ED_MAX_FRAME_BYTES - 1u)
/* Largest decoded frame: one COBS byte less [bytes]. */
#define ED_MAX_DECODED_BYTES (ED_MAX_ENCODED_BYTES - 1u)

#define ED_NO_ECHO_MM 0xFFFFu /* range meaning "no echo within the timeout" */
#define ED_MIN_RANGE_MM 20u   /* [mm] HC-SR04 blind zone */
#define ED_MAX_RANGE_MM 4000u /* [mm] HC-SR04 rated range */
#define ED_PERMILLE_MAX 1000  /* [permille] full duty */

/* Message type byte (docs/protocol.md, type table). */
enum ed_msg_type {
    ED_SENSOR_RANGES = 0x01, /* device -> host, 25-byte payload */
    ED_MOTOR_COMMAND = 0x02, /* host -> device, 6-byte payload */
    ED_HEARTBEAT = 0x03,     /* both, 4-byte payload */
    ED_DEVICE_STATUS = 0x04  /* device -> host, 16-byte payload */
};

/* SensorStatus bits, one byte per sensor. */
enum {
    ED_STATUS_NO_ECHO = 0x01, /* no echo within range; set exactly when the range is ED_NO_ECHO_MM */
    ED_STATUS_STUCK = 0x02,
    ED_STATUS_TIMEOUT = 0x04, /* the echo line misbehaved: sensor unplugged or broken */
    ED_STATUS_STALE = 0x08,
    ED_STATUS_HELD = 0x10, /* this sweep's ping missed: the sensor's last good reading, repeated */
    ED_STATUS_MASK = 0x1F
};

/* FaultFlags bits of DEVICE_STATUS. */
enum {
    ED_FAULT_WATCHDOG_TRIPPED = 0x0001,
    ED_FAULT_SENSOR = 0x0002,
    ED_FAULT_BROWNOUT = 0x0004,
    ED_FAULT_RX_OVERFLOW = 0x0008,
    ED_FAULT_MASK = 0x000F
};

/* DISARMED: since its last reset the device has had no STOP, and obeys no motion. */
enum ed_watchdog_state { ED_WD_ARMED = 0, ED_WD_TRIPPED = 1, ED_WD_DISABLED = 2, ED_WD_DISARMED = 3 };

/* ResetCause bits of DEVICE_STATUS: the ATmega328P's MCUSR bits; 0 = unknown. */
enum {
    ED_RESET_POWER_ON = 0x01,
    ED_RESET_EXTERNAL = 0x02,
    ED_RESET_BROWNOUT = 0x04,
    ED_RESET_WATCHDOG = 0x08,
    ED_RESET_MASK = 0x0F
};
#define ED_MAX_HELD_SWEEPS_LIMIT 15u /* largest max_held_sweeps: a 4-bit field on CAN */

/* The action codes of MOTOR_COMMAND (echodrive/layout.py, Motion). Every code
 * is duties to the device; STOP always means 0/0. */
enum ed_motion {
    ED_FORWARD = 0,
    ED_STOP = 1,
    ED_LEFT = 2,
    ED_RIGHT = 3,
    ED_SPIN_LEFT = 4,  /* turn on the spot, counter-clockwise */
    ED_SPIN_RIGHT = 5, /* turn on the spot, clockwise */
    ED_REVERSE = 6,    /* straight back, slowly */
    ED_MANUAL = 7,     /* duties a person chose, any signs */
    ED_MOTION_COUNT = 8
};

struct ed_sensor_ranges {
    uint32_t device_time_us; /* [us] device clock, wraps */
    uint16_t ranges_mm[ED_NUM_SENSORS]; /* [mm] 20..4000 or ED_NO_ECHO_MM */
    uint8_t status[ED_NUM_SENSORS];     /* SensorStatus bits */
};

struct ed_motor_command {
    uint8_t action;         /* enum ed_motion */
    uint8_t answers_seq;    /* seq of the SENSOR_RANGES frame answered */
    int16_t left_permille;  /* [permille] -1000..1000, negative: reverse */
    int16_t right_permille; /* [permille] -1000..1000 */
};

struct ed_heartbeat {
    uint32_t uptime_ms; /* [ms] sender's uptime, wraps */
};

struct ed_device_status {
    uint16_t firmware_version; /* major << 8 | minor */
    uint16_t fault_flags;      /* FaultFlags bits */
    uint16_t crc_errors;       /* [frames] saturating */
    uint16_t framing_errors;   /* [frames] saturating */
    uint32_t commands_received; /* [frames] wraps */
    uint8_t watchdog;          /* enum ed_watchdog_state */
    uint8_t reset_cause;       /* ED_RESET_* bits of the last restart */
    uint8_t max_held_sweeps;   /* [sweeps] 0..ED_MAX_HELD_SWEEPS_LIMIT */
    uint8_t unknown_motions;   /* [frames] saturating */
};

struct ed_message {
    uint8_t type; /* enum ed_msg_type */
    uint8_t seq;  /* per-type 8-bit sequence number */
    union {
        struct ed_sensor_ranges sensor;
        struct ed_motor_command motor;
        struct ed_heartbeat heartbeat;
        struct ed_device_status status;
    } u;
};

/* Why a frame was dropped; the order is the order of the checks. */
enum ed_reject {
    ED_OK = 0,
    ED_REJECT_OVERSIZE = 1, /* more than 63 bytes between delimiters */
    ED_REJECT_FRAMING = 2,  /* not valid COBS, or shorter than header + CRC */
    ED_REJECT_CRC = 3,
    ED_REJECT_VERSION = 4,
    ED_REJECT_UNKNOWN_TYPE = 5,
    ED_REJECT_LENGTH = 6, /* payload length wrong for the type */
    ED_REJECT_VALUE = 7,  /* a field outside its valid values */
    ED_REJECT_MOTION = 8, /* a MOTOR_COMMAND action that is no enum ed_motion (checked first) */
    ED_REJECT_COUNT = 9
};

/* CRC-16/GENIBUS (poly 0x1021, init 0xFFFF, MSB first, xorout 0xFFFF). */
uint16_t ed_crc16(const uint8_t *data, size_t n);

/* COBS-encode n bytes into out (no delimiter); returns the encoded length,
 * or 0 if cap is too small. out must not overlap data. */
size_t ed_cobs_encode(const uint8_t *data, size_t n, uint8_t *out, size_t cap);

/* Undo ed_cobs_encode; returns the decoded length or -1 if the input is
 * empty, holds a 0x00, a code byte points past its end, or the output does
 * not fit cap. out may equal in (decoding in place is safe). */
long ed_cobs_decode(const uint8_t *in, size_t n, uint8_t *out, size_t cap);

/* Payload size of a message type [bytes]; 0 for an unknown type. */
uint8_t ed_payload_bytes(uint8_t type);

/* ED_OK if every field of m is in its valid values, else ED_REJECT_VALUE
 * (ED_REJECT_MOTION for an unknown action code, ED_REJECT_UNKNOWN_TYPE for a
 * type that is not one of the four). */
enum ed_reject ed_check_values(const struct ed_message *m);

/* The complete wire frame of m, trailing 0x00 included, into out; returns
 * its length, or 0 if a field is outside its valid values (the encoder
 * refuses, it never clamps) or out is shorter than the frame. */
size_t ed_encode(const struct ed_message *m, uint8_t *out, size_t cap);

/* Decode one delimiter-free frame of n bytes. buf is scratch of at least
 * ED_MAX_ENCODED_BYTES bytes (may equal enc). */
enum ed_reject ed_parse(const uint8_t *enc, size_t n, uint8_t *buf, struct ed_message *out);

/* What a stream decoder has seen; the fields of the Python DecoderStats. */
struct ed_decoder_stats {
    uint32_t frames_ok;
    uint32_t rejects[ED_REJECT_COUNT]; /* indexed by enum ed_reject; [0] unused */
    uint32_t seq_gaps_by_type[4];      /* index: type - 1 */
    uint32_t seq_repeats;
    uint32_t bytes_discarded;          /* encoded bytes of dropped frames */
};

/* Incremental decoder: cuts the byte stream at each 0x00 and judges each
 * piece; memory is bounded by one maximum frame whatever the peer sends. */
struct ed_decoder {
    uint8_t buf[ED_MAX_ENCODED_BYTES];
    uint8_t len;
    uint8_t discarding;   /* inside an oversize piece, waiting for 0x00 */
    uint8_t seq_seen;     /* bit (type - 1): a frame of that type was accepted */
    uint8_t last_seq[4];  /* last accepted seq per type */
    uint8_t last_reject;  /* enum ed_reject of the most recent dropped frame */
    struct ed_decoder_stats stats;
};

void ed_decoder_init(struct ed_decoder *d);
/* Forget the partial frame and the sequence history; counters stay. */
void ed_decoder_reset(struct ed_decoder *d);
/* Feed one byte; returns 1 and fills out when it completes a valid frame. */
int ed_decoder_feed(struct ed_decoder *d, uint8_t byte, struct ed_message *out);
/* Dropped frames for any reason. */
uint32_t ed_decoder_dropped(const struct ed_decoder *d);

#endif
