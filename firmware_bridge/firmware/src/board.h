/*
 * What the device logic needs from a board: time, HC-SR04 triggers and echo
 * edges, motor outputs, the host link and the watchdog.
 *
 * board_avr.c implements it on the ATmega328P (pins in board_config.h); a
 * host test can implement it with fakes. Portable header: no AVR includes.
 */
#ifndef ECHODRIVE_BOARD_H
#define ECHODRIVE_BOARD_H

#include <stdint.h>

/* Echo edges captured since the last board_echo_take() of that sensor. */
enum { ED_ECHO_ROSE = 0x01, ED_ECHO_FELL = 0x02 };

/* Pins, timers, UART and interrupts; motors are off when it returns. */
void board_init(void);
/* Cause of the last reset, saved at boot: the ED_RESET_* bits of codec.h,
 * which are the ATmega328P's MCUSR bits; 0 if a bootloader cleared them. */
uint8_t board_reset_flags(void);
/* [us] since boot; wraps after 71.6 min like device_time_us. */
uint32_t board_micros(void);

/* Fire the HC-SR04s of one slot (0..2): a trigger pulse on its TRIG line. */
void board_trigger(uint8_t slot);
/* Bit i: echo line of sensor i is high now. */
uint8_t board_echo_levels(void);
/* Forget captured edges of the sensors in mask (before a new ping). */
void board_echo_arm(uint8_t mask);
/* ED_ECHO_* edges seen for sensor i since the last call, with their times
 * [us]; clears them. The times come from the pin-change interrupt. */
uint8_t board_echo_take(uint8_t sensor, uint32_t *rise_us, uint32_t *fall_us);

/* Motor duty [permille], -1000..1000; the sign selects the direction. */
void board_motors(int16_t left_permille, int16_t right_permille);
void board_led(uint8_t on);

/* Received bytes, at most cap; returns how many. */
uint8_t board_uart_read(uint8_t *buf, uint8_t cap);
/* Queue n bytes for sending: all of them (1) or, if they do not fit, none (0). */
uint8_t board_uart_write(const uint8_t *data, uint8_t n);
/* 1 if received bytes were lost since the last call (RX overflow). */
uint8_t board_take_rx_overflow(void);

/* Tell the hardware watchdog the main loop is alive. */
void board_watchdog_kick(void);
/* Sleep until the next interrupt (at the latest the 1 ms tick). */
void board_idle(void);

#ifdef ECHODRIVE_TEST_STALL
/* Test builds only: interrupts off for about us [us], as a slow interrupt would hold them. */
void board_test_block_interrupts(uint16_t us);
#endif

#endif
