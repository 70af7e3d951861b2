/*
 * The device logic of the echodrive car controller, as docs/protocol.md
 * ("Device requirements") asks of a device: the HC-SR04 firing schedule,
 * one SENSOR_RANGES frame per sweep, MOTOR_COMMAND handling, the 250 ms
 * motor watchdog, the DEVICE_STATUS greeting at boot and every second. It
 * talks from boot on, whether anyone listens or not.
 *
 * Portable C99 on top of board.h; no AVR headers.
 */
#ifndef ECHODRIVE_DEVICE_H
#define ECHODRIVE_DEVICE_H

#include <stdint.h>

#include "codec.h"

#define ED_FIRMWARE_VERSION 0x0200u /* 2.0, major << 8 | minor, as the emulator */

/* Firing schedule (docs/emulator.md, "realtime"): three slots per 100 ms
 * sweep; sensors fired together are >= 75 deg apart and angular neighbours
 * are in different slots, >= 33.3 ms apart. Bit i = sensor i. */
#define ED_SWEEP_US 100000UL /* [us] one sweep per 0.1 s control period */
#define ED_SLOTS 3u
#define ED_SLOT_OFFSETS_US {0UL, 33333UL, 66667UL} /* [us] from sweep start */
#define ED_SLOT_SENSORS {0x49u, 0x12u, 0x24u}     /* {0,3,6}, {1,4}, {2,5} */
#define ED_ALL_SENSORS 0x7Fu

/* HC-SR04 echo timing. The datasheet gives range [cm] = echo [us] / 58;
 * the simulator's sensor model (sim/sensors.py) takes cm = echo_us // 58 and
 * reads no echo for cm >= 400, so a pulse of 400 * 58 us or more (the module
 * holds about 38 ms when nothing answers, some clones over 100 ms) is a
 * no-echo without waiting for its end. Modules raise the echo line 0.5..2.5
 * ms after the trigger; no rising edge within 5.8 ms (NewPing's
 * MAX_SENSOR_DELAY) means this ping missed. */
#define ED_US_PER_CM 58UL
#define ED_NO_ECHO_CM 400UL
#define ED_NO_ECHO_US (ED_NO_ECHO_CM * ED_US_PER_CM) /* [us] 23.2 ms */
#define ED_ECHO_RISE_TIMEOUT_US 5800UL               /* [us] */

#define ED_WATCHDOG_US 250000UL     /* [us] no valid command this long: motors stop */
#define ED_STATUS_PERIOD_US 1000000UL /* [us] periodic DEVICE_STATUS */
/* A non-STOP command must answer the latest sensor frame or the one before:
 * older answers come from data more than one sweep old (docs/protocol.md,
 * "Device requirements", the rule firmware_bridge/device/commands.py
 * implements for the emulator). */
#define ED_MAX_ANSWER_AGE 1u
/* Test builds only (-DECHODRIVE_TEST_STALL): a HEARTBEAT with the first
 * uptime stops the main loop so the hardware watchdog must reset the MCU;
 * one with the second holds interrupts off for ED_TEST_BLOCK_US, as a slow
 * interrupt would, so bytes arriving meanwhile overrun the UART. */
#define ED_TEST_STALL_MAGIC 0x057A11EDUL
#define ED_TEST_BLOCK_MAGIC 0x0B10C4EDUL
#define ED_TEST_BLOCK_US 2000u /* [us] */

struct ed_device {
    struct ed_decoder rx;
    struct ed_sensor_ranges sweep; /* readings of the sweep being measured */
    uint32_t fire_us[ED_NUM_SENSORS]; /* [us] trigger time of each sensor's ping */
    uint32_t rise_us[ED_NUM_SENSORS]; /* [us] echo rising edge */
    uint32_t sweep_start_us;
    uint32_t status_due_us;
    uint32_t last_command_us;
    uint32_t commands_received; /* valid MOTOR_COMMAND frames, applied or not */
    uint32_t commands_ignored;  /* stale, repeated or disarmed non-STOP commands (no wire field) */
    uint32_t frames_not_queued; /* frames the TX buffer had no room for */
    uint8_t measuring;   /* bit i: sensor i pinged, reading not resolved */
    uint8_t echo_high;   /* bit i: its echo rose, waiting for the fall */
    uint8_t resolved;    /* bit i: reading of this sweep is final */
    uint8_t next_slot;   /* 0..2: next slot to fire; ED_SLOTS: all fired */
    uint8_t sweep_sent;  /* this sweep's frame is done */
    uint8_t sensor_seq;
    uint8_t status_seq;
    uint8_t sent_any;    /* a sensor frame went out since boot */
    uint8_t last_sent_seq;
    uint8_t command_seen; /* a command was applied since boot */
    uint8_t last_command_seq;
    uint8_t watchdog;    /* enum ed_watchdog_state: DISARMED until the first STOP */
    uint8_t fed;         /* a command was applied since boot */
    uint8_t sensor_fault; /* a sensor of the last sweep reported TIMEOUT */
    uint8_t reset_cause; /* ED_RESET_* bits of this boot */
    uint16_t latched_faults; /* reported in the next DEVICE_STATUS, then cleared */
    /* Missed pings: each sensor's last good reading, and how many sweeps in a
     * row it has been held. */
    uint16_t good_mm[ED_NUM_SENSORS];
    uint8_t good_status[ED_NUM_SENSORS];
    uint8_t held[ED_NUM_SENSORS];
    uint8_t have_good;   /* bit i: good_mm[i] may be held */
    /* Motors, [0] left and [1] right: the commanded duty [permille], what the
     * pins drive, the sign the channel last drove with and since when [us]
     * it has been at 0 (the reversal dead time). */
    int16_t target[2], out[2];
    int8_t last_sign[2];
    uint32_t zero_since_us[2];
};

/* Start at now_us with the motors stopped and greet: a 0x00 that flushes
 * the line, then a DEVICE_STATUS. reset_flags are ED_RESET_* bits. */
void ed_device_init(struct ed_device *d, uint32_t now_us, uint8_t reset_flags);
/* One main-loop step: received bytes, echoes, the firing schedule, the
 * motor watchdog and the periodic status. Never blocks. */
void ed_device_poll(struct ed_device *d);

/* Reading of one echo pulse of width_us: mm and SensorStatus. */
void ed_range_from_echo(uint32_t width_us, uint16_t *mm, uint8_t *status);

#endif
