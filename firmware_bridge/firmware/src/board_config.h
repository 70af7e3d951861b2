/*
 * Wiring and clock of the echodrive car board: an ATmega328P at 16 MHz
 * (Arduino Uno or Nano), seven HC-SR04s, a two-channel PWM + DIR motor
 * driver and a UART to the car computer. The one place for pin numbers; the
 * firmware's board layer (board_avr.c) and the simulation harness (fil/)
 * both read it. Portable header: no AVR includes.
 *
 * A pin is ED_PIN(port, bit) with the Arduino name in the comment. Sources:
 * ATmega328P datasheet (Microchip DS40002061B) sections "Pin Configurations"
 * and "Alternate Port Functions"; Arduino Uno Rev3 schematic for D/A names;
 * HC-SR04 datasheet (Cytron/ElecFreaks) for the sensor.
 */
#ifndef ECHODRIVE_BOARD_CONFIG_H
#define ECHODRIVE_BOARD_CONFIG_H

#ifndef F_CPU
/* [Hz] the Uno's 16 MHz ceramic resonator (+-0.5 %; the Uno's USB bridge has
 * the crystal), a crystal on most Nanos */
#define F_CPU 16000000UL
#endif
/* [bit/s] UART rate, 8N1 (docs/protocol.md): 250,000 is exact at 16 MHz
 * (UBRR 7 with U2X). `make BAUD=115200` builds 115,200, which the AVR
 * makes 2.1 % fast (UBRR 16 with U2X: 117,647 bit/s); docs/firmware.md,
 * "Baud rate". */
#ifndef ED_UART_BAUD
#define ED_UART_BAUD 250000UL
#endif
/* UART0 in double speed (U2X): UBRR = F_CPU / (8 baud) - 1, rounded, and
 * the rate it makes (datasheet "Examples of Baud Rate Setting"). More than
 * 2.5 % off, a receiver misreads bytes: such a rate does not build. */
#define ED_UART_UBRR ((F_CPU + 4u * ED_UART_BAUD) / (8u * ED_UART_BAUD) - 1u)
#define ED_UART_ACTUAL_BAUD (F_CPU / (8u * (ED_UART_UBRR + 1u))) /* [bit/s] */
#if ED_UART_ACTUAL_BAUD * 1000u > ED_UART_BAUD * 1025u || \
    ED_UART_ACTUAL_BAUD * 1000u < ED_UART_BAUD * 975u
#error "ED_UART_BAUD is more than 2.5 % off what the UART can make from F_CPU"
#endif

#define ED_PORT_B 0
#define ED_PORT_C 1
#define ED_PORT_D 2
#define ED_PIN(port, bit) ((ED_PORT_##port) << 3 | (bit))
#define ED_PIN_PORT(pin) ((pin) >> 3) /* 0: port B, 1: C, 2: D */
#define ED_PIN_BIT(pin) ((pin) & 7)
#define ED_PIN_PORT_LETTER(pin) ((char)('B' + ED_PIN_PORT(pin)))

/* UART0 (fixed by the chip): D0 = PD0 RXD, D1 = PD1 TXD. On an Uno these
 * go to the USB bridge; on a Raspberry Pi wire TXD->GPIO15 RXD and
 * RXD<-GPIO14 TXD through a 5 V <-> 3.3 V level shifter. The firmware
 * talks from boot on: a USB bridge or a UART drops what nobody reads. */

/* Motor driver in PWM + DIR mode (L298N: PWM on ENA/ENB, DIR on IN1/IN3
 * with IN2/IN4 driven inverted; TB6612FNG: PWMA/PWMB and AIN1/BIN1, with
 * AIN2/BIN2 inverted; or a PWM + DIR driver such as the Cytron MDD10A).
 * The PWM pins must be OC1A and OC1B: Timer1 generates the duty in
 * hardware. Put 10 kOhm pull-downs on both PWM lines so the motors stay
 * off while the MCU is in reset or in its bootloader (its pins are inputs
 * then). */
#define ED_PIN_MOTOR_L_PWM ED_PIN(B, 1) /* D9 = OC1A */
#define ED_PIN_MOTOR_L_DIR ED_PIN(D, 4) /* D4 */
#define ED_PIN_MOTOR_R_DIR ED_PIN(D, 7) /* D7 */
#define ED_PIN_MOTOR_R_PWM ED_PIN(B, 2) /* D10 = OC1B */
/* DIR level that means reverse (negative permille); the other is forward. */
#define ED_DIR_REVERSE_LEVEL 1
/* [ms] A motor whose duty changes sign first stays at 0 this long, so a
 * spinning motor is never driven the other way at once (about twice its
 * stall current). 50..100 ms; docs/firmware.md, "Motor slew rule". */
#define ED_REVERSE_DEAD_TIME_MS 60u

/* HC-SR04 triggers: one line per firing slot, shared by the sensors of the
 * slot (they are fired together anyway). */
#define ED_PIN_TRIG_A ED_PIN(B, 0) /* D8: sensors 0, 3, 6 */
#define ED_PIN_TRIG_B ED_PIN(D, 2) /* D2: sensors 1, 4 */
#define ED_PIN_TRIG_C ED_PIN(D, 3) /* D3: sensors 2, 5 */
#define ED_TRIG_PINS {ED_PIN_TRIG_A, ED_PIN_TRIG_B, ED_PIN_TRIG_C}
#define ED_TRIG_PULSE_US 10 /* [us] HC-SR04 datasheet: >= 10 us high starts a ping */

/* HC-SR04 echoes, sensor index 0 = rightmost (-75 deg) .. 6 = leftmost
 * (+75 deg), as echodrive/layout.py. Each is a pin-change interrupt pin
 * (PCINT8..13 on port C, PCINT21 on port D), inputs with the AVR's pull-up
 * on: an unplugged or broken wire reads high, a stuck line, never noise
 * that looks like a range. */
#define ED_PIN_ECHO0 ED_PIN(C, 0) /* A0, -75 deg */
#define ED_PIN_ECHO1 ED_PIN(C, 1) /* A1, -60 deg */
#define ED_PIN_ECHO2 ED_PIN(C, 2) /* A2, -30 deg */
#define ED_PIN_ECHO3 ED_PIN(C, 3) /* A3,   0 deg */
#define ED_PIN_ECHO4 ED_PIN(C, 4) /* A4, +30 deg */
#define ED_PIN_ECHO5 ED_PIN(C, 5) /* A5, +60 deg */
#define ED_PIN_ECHO6 ED_PIN(D, 5) /* D5, +75 deg */
#define ED_ECHO_PINS                                                                     \
    {ED_PIN_ECHO0, ED_PIN_ECHO1, ED_PIN_ECHO2, ED_PIN_ECHO3, ED_PIN_ECHO4, ED_PIN_ECHO5, \
     ED_PIN_ECHO6}

/* Lit while commands drive the motors: an LED and 1 kOhm to GND on D6 (the
 * Uno's on-board LED is on D13, which the SPI bus takes). */
#define ED_PIN_LED ED_PIN(D, 6) /* D6 */
/* Free for an MCP2515 CAN controller: D11 MOSI (PB3), D12 MISO (PB4), D13
 * SCK (PB5), the ATmega328P's SPI pins. Its chip select takes D6 in a CAN
 * build (the LED goes). D10 (PB2, SPI's SS) stays OC1B, the right motor's
 * PWM: Timer1's two outputs are fixed to PB1 and PB2, and as an output SS
 * keeps the SPI master mode. docs/firmware.md, "Wiring". */

/* Timer1: the clock and the motor PWM. Fast PWM mode 14 (TOP = ICR1 =
 * 1999) at F_CPU / 8 = 2 MHz: 0.5 us ticks, one PWM cycle and one overflow
 * interrupt per 1 ms; micros are ms * 1000 + TCNT1 / 2 (datasheet "16-bit
 * Timer/Counter1", "Fast PWM Mode"). 2000 steps per cycle make every whole
 * permille exact: p permille is high for 2p ticks (OCR1x = 2p - 1). 1 kHz
 * suits the L298N (slow switching) and any driver rated for more. */
#define ED_TIMER1_PRESCALER 8
#define ED_TICK_US 1000UL /* [us] */
#define ED_PWM_STEPS 2000 /* timer ticks per PWM cycle, TOP + 1 */
#define ED_PWM_PERIOD_CYCLES (ED_TIMER1_PRESCALER * ED_PWM_STEPS) /* [CPU cycles] 16000 */
/* Hardware watchdog: WDP = 3, 16K cycles of the 128 kHz watchdog
 * oscillator = 128 ms typ. (datasheet "Watchdog Timer Prescale Select";
 * avr-libc WDTO_120MS). The main loop wakes every 1 ms, so only a stall
 * lets it expire; the reset then stops the motors, well inside the
 * 250 ms of the protocol's motor watchdog. */
#define ED_WDT_PRESCALE 3

/* [sweeps] A ping that misses (no echo rose within its window, or the line
 * was still high from the last one) repeats the sensor's last good reading
 * with HELD for at most this many sweeps in a row; then it reads TIMEOUT.
 * Reported in DEVICE_STATUS (max_held_sweeps, 0..15); the emulator's
 * firmware_bridge/device/config.py MAX_HELD_SWEEPS is the same. */
#define ED_MAX_HELD_SWEEPS 2u

#endif
