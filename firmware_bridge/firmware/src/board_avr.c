/*
 * Board layer on the ATmega328P: the one file with AVR registers.
 *
 * Timer1 is the clock (1 ms overflow interrupt, 0.5 us counter) and makes
 * the motor PWM on OC1A/OC1B, pin-change interrupts timestamp the HC-SR04 echo edges
 * (the ISR only stores times and sets flags; the device logic turns them
 * into ranges), and UART0 moves bytes through two ring buffers. Pins and
 * clock choices are in board_config.h.
 */
#include <avr/interrupt.h>
#include <avr/io.h>
#include <avr/sleep.h>
#include <avr/wdt.h>
#include <util/atomic.h>
#include <util/delay.h>

#include "board.h"
#include "board_config.h"
#include "codec.h"

#if ED_PIN_MOTOR_L_PWM != ED_PIN(B, 1) || ED_PIN_MOTOR_R_PWM != ED_PIN(B, 2)
#error "motor PWM pins must be OC1A (PB1) and OC1B (PB2): Timer1 drives them"
#endif
#if F_CPU / ED_TIMER1_PRESCALER / ED_PWM_STEPS != 1000000UL / ED_TICK_US || \
    F_CPU / ED_TIMER1_PRESCALER != 2000000UL
#error "Timer1 must tick at 2 MHz (micros = ticks / 2) and wrap once per ED_TICK_US"
#endif
_Static_assert(_BV(PORF) == ED_RESET_POWER_ON && _BV(EXTRF) == ED_RESET_EXTERNAL &&
                   _BV(BORF) == ED_RESET_BROWNOUT && _BV(WDRF) == ED_RESET_WATCHDOG,
               "the wire's ResetCause bits must be the MCUSR bits");

/* Data-space addresses of a port's registers: PINB 0x23, DDRB 0x24, PORTB
 * 0x25, and 3 more per port for C and D; PCMSK0..2 at 0x6B..0x6D (datasheet
 * "Register Summary"). */
#define PIN_R(pin) _SFR_MEM8(0x23 + 3 * ED_PIN_PORT(pin))
#define DDR_R(pin) _SFR_MEM8(0x24 + 3 * ED_PIN_PORT(pin))
#define PORT_R(pin) _SFR_MEM8(0x25 + 3 * ED_PIN_PORT(pin))
#define PCMSK_R(pin) _SFR_MEM8(0x6B + ED_PIN_PORT(pin))
#define MASK(pin) ((uint8_t)(1u << ED_PIN_BIT(pin)))
#define HIGH(pin) (PORT_R(pin) |= MASK(pin))
#define LOW(pin) (PORT_R(pin) &= (uint8_t)~MASK(pin))
#define OUTPUT(pin) (DDR_R(pin) |= MASK(pin))
#define IS_HIGH(pin) ((PIN_R(pin) & MASK(pin)) != 0)

/* Ring buffers, sizes powers of two. RX: the loop drains it at least every
 * 1 ms while 25 bytes arrive per ms at 250,000 bit/s; 64 holds a whole
 * maximum frame. TX: a sensor frame (32 bytes) and two status frames (23
 * each) queued at once still fit. */
#define RX_SIZE 64u
#define TX_SIZE 128u

static uint8_t reset_flags __attribute__((section(".noinit")));
static volatile uint32_t ms_count;
static volatile uint8_t rx_buf[RX_SIZE], rx_head, rx_tail, rx_lost;
static volatile uint8_t tx_buf[TX_SIZE], tx_head, tx_tail;
static volatile uint8_t echo_prev, echo_rose, echo_fell;
static volatile uint32_t echo_rise_us[7], echo_fall_us[7];
static uint16_t duty_ocr[2];
static uint8_t duty_mode[2], dir_rev[2]; /* [0] left (OC1A), [1] right (OC1B) */

/* Timer1's 16-bit registers (TCNT1, OCR1A/B, ICR1) are written as two byte
 * stores through one TEMP byte they share; reading TCNT1 (board_micros, in
 * the echo interrupt too) overwrites it. An interrupt between the stores
 * would put its TCNT1 high byte in the register: every such write is in an
 * ATOMIC_BLOCK (datasheet "Accessing 16-bit Registers"; avr-libc FAQ). The
 * firmware tests check that none is outside one. */

/* Before main and before .data/.bss are set up: keep the reset cause and
 * stop the watchdog, which stays on at the shortest period after a
 * watchdog reset (avr-libc <avr/wdt.h> documentation). */
void ed_early_init(void) __attribute__((naked, used, section(".init3")));
void ed_early_init(void)
{
    reset_flags = MCUSR & ED_RESET_MASK; /* 0 if a bootloader cleared it (Optiboot does) */
    MCUSR = 0;
    wdt_disable();
}

uint8_t board_reset_flags(void)
{
    return reset_flags;
}

ISR(TIMER1_OVF_vect)
{
    ms_count++;
}

uint32_t board_micros(void)
{
    uint32_t ms;
    uint16_t ticks;
    uint8_t sreg = SREG;
    cli();
    ms = ms_count;
    ticks = TCNT1;
    if ((TIFR1 & _BV(TOV1)) && ticks < ED_PWM_STEPS / 2u)
        ms++; /* the counter wrapped, its interrupt is still pending */
    SREG = sreg;
    return ms * ED_TICK_US + (ticks >> 1);
}

/* -- HC-SR04 ------------------------------------------------------------------ */

#define ECHO_BIT(i, pin) (IS_HIGH(pin) ? (uint8_t)(1u << (i)) : 0u)

uint8_t board_echo_levels(void)
{
    return ECHO_BIT(0, ED_PIN_ECHO0) | ECHO_BIT(1, ED_PIN_ECHO1) | ECHO_BIT(2, ED_PIN_ECHO2) |
           ECHO_BIT(3, ED_PIN_ECHO3) | ECHO_BIT(4, ED_PIN_ECHO4) | ECHO_BIT(5, ED_PIN_ECHO5) |
           ECHO_BIT(6, ED_PIN_ECHO6);
}

/* Pin change on an echo line: timestamp the edges, nothing more. */
ISR(PCINT0_vect)
{
    uint32_t now = board_micros();
    uint8_t level = board_echo_levels();
    uint8_t changed = level ^ echo_prev;
    echo_prev = level;
    for (uint8_t i = 0; i < 7u; i++) {
        uint8_t bit = (uint8_t)(1u << i);
        if (!(changed & bit))
            continue;
        if (level & bit) {
            echo_rise_us[i] = now;
            echo_rose |= bit;
        } else {
            echo_fall_us[i] = now;
            echo_fell |= bit;
        }
    }
}
ISR(PCINT1_vect, ISR_ALIASOF(PCINT0_vect));
ISR(PCINT2_vect, ISR_ALIASOF(PCINT0_vect));

void board_echo_arm(uint8_t mask)
{
    ATOMIC_BLOCK(ATOMIC_RESTORESTATE)
    {
        echo_rose &= (uint8_t)~mask;
        echo_fell &= (uint8_t)~mask;
    }
}

uint8_t board_echo_take(uint8_t sensor, uint32_t *rise_us, uint32_t *fall_us)
{
    uint8_t bit = (uint8_t)(1u << sensor), ev = 0;
    ATOMIC_BLOCK(ATOMIC_RESTORESTATE)
    {
        if (echo_rose & bit)
            ev |= ED_ECHO_ROSE;
        if (echo_fell & bit)
            ev |= ED_ECHO_FELL;
        echo_rose &= (uint8_t)~bit;
        echo_fell &= (uint8_t)~bit;
        *rise_us = echo_rise_us[sensor];
        *fall_us = echo_fall_us[sensor];
    }
    return ev;
}

#define PULSE(pin)                        \
    do {                                  \
        HIGH(pin);                        \
        _delay_us(ED_TRIG_PULSE_US);      \
        LOW(pin);                         \
    } while (0)

void board_trigger(uint8_t slot)
{
    if (slot == 0)
        PULSE(ED_PIN_TRIG_A);
    else if (slot == 1)
        PULSE(ED_PIN_TRIG_B);
    else
        PULSE(ED_PIN_TRIG_C);
}

/* -- motors ----------------------------------------------------------------------- */

enum { PWM_OFF = 0, PWM_ON = 1, PWM_FULL = 2 };

/* Set one channel; registers are written only when something changes.
 * 1..999 permille: the pin is high for OCR + 1 of the cycle's 2000 ticks,
 * so OCR = 2p - 1 gives exactly p permille. */
static void pwm_set(uint8_t ch, uint16_t p)
{
    uint8_t mode = p == 0 ? PWM_OFF : (p >= 1000u ? PWM_FULL : PWM_ON);
    uint16_t ocr = mode == PWM_ON ? (uint16_t)(2u * p - 1u) : 0u;
    uint8_t com = ch ? _BV(COM1B1) : _BV(COM1A1);
    if (mode == duty_mode[ch] && ocr == duty_ocr[ch])
        return;
    if (mode == PWM_ON) {
        ATOMIC_BLOCK(ATOMIC_RESTORESTATE)
        {
            if (ch)
                OCR1B = ocr; /* double-buffered: takes effect at the next BOTTOM */
            else
                OCR1A = ocr;
        }
        TCCR1A |= com; /* clear on compare match, set at BOTTOM */
    } else {
        /* 0 and 1000 permille are constant levels from the port, without
         * fast PWM's one-tick spike at OCR = 0. */
        TCCR1A &= (uint8_t)~com;
        if (ch) {
            if (mode == PWM_FULL) HIGH(ED_PIN_MOTOR_R_PWM); else LOW(ED_PIN_MOTOR_R_PWM);
        } else {
            if (mode == PWM_FULL) HIGH(ED_PIN_MOTOR_L_PWM); else LOW(ED_PIN_MOTOR_L_PWM);
        }
    }
    duty_mode[ch] = mode;
    duty_ocr[ch] = ocr;
}

static void dir_set(uint8_t ch, uint8_t reverse)
{
    uint8_t level = reverse ? ED_DIR_REVERSE_LEVEL : !ED_DIR_REVERSE_LEVEL;
    dir_rev[ch] = reverse;
    if (ch) {
        if (level) HIGH(ED_PIN_MOTOR_R_DIR); else LOW(ED_PIN_MOTOR_R_DIR);
    } else {
        if (level) HIGH(ED_PIN_MOTOR_L_DIR); else LOW(ED_PIN_MOTOR_L_DIR);
    }
}

static void motor_set(uint8_t ch, int16_t permille)
{
    uint8_t reverse = permille < 0;
    uint16_t p = (uint16_t)(reverse ? -permille : permille);
    if (p != 0 && reverse != dir_rev[ch]) {
        pwm_set(ch, 0); /* no drive while the direction flips */
        dir_set(ch, reverse);
    }
    pwm_set(ch, p);
}

void board_motors(int16_t left_permille, int16_t right_permille)
{
    motor_set(0, left_permille);
    motor_set(1, right_permille);
}

/* -- host link ---------------------------------------------------------------------- */

void board_led(uint8_t on)
{
    if (on)
        HIGH(ED_PIN_LED);
    else
        LOW(ED_PIN_LED);
}

ISR(USART_RX_vect)
{
    uint8_t status = UCSR0A;
    uint8_t byte = UDR0;
    uint8_t next = (uint8_t)((rx_head + 1u) & (RX_SIZE - 1u));
    if ((status & _BV(DOR0)) || next == rx_tail) {
        rx_lost = 1; /* hardware overrun or full buffer: bytes are gone */
        if (next == rx_tail)
            return;
    }
    rx_buf[rx_head] = byte;
    rx_head = next;
}

ISR(USART_UDRE_vect)
{
    if (tx_head == tx_tail) {
        UCSR0B &= (uint8_t)~_BV(UDRIE0);
        return;
    }
    UDR0 = tx_buf[tx_tail];
    tx_tail = (uint8_t)((tx_tail + 1u) & (TX_SIZE - 1u));
}

uint8_t board_uart_read(uint8_t *buf, uint8_t cap)
{
    uint8_t n = 0;
    while (n < cap && rx_tail != rx_head) {
        buf[n++] = rx_buf[rx_tail];
        rx_tail = (uint8_t)((rx_tail + 1u) & (RX_SIZE - 1u));
    }
    return n;
}

uint8_t board_uart_write(const uint8_t *data, uint8_t n)
{
    uint8_t head = tx_head;
    uint8_t room = (uint8_t)((tx_tail - head - 1u) & (TX_SIZE - 1u));
    if (n > room)
        return 0;
    for (uint8_t i = 0; i < n; i++) {
        tx_buf[head] = data[i];
        head = (uint8_t)((head + 1u) & (TX_SIZE - 1u));
    }
    tx_head = head;
    UCSR0B |= _BV(UDRIE0);
    return 1;
}

uint8_t board_take_rx_overflow(void)
{
    uint8_t lost;
    ATOMIC_BLOCK(ATOMIC_RESTORESTATE)
    {
        lost = rx_lost;
        rx_lost = 0;
    }
    return lost;
}

/* -- setup, watchdog, sleep ------------------------------------------------------------ */

static void pins_init(void)
{
    /* Motors first: PWM and DIR low (off, forward) before anything else. */
    LOW(ED_PIN_MOTOR_L_PWM);
    LOW(ED_PIN_MOTOR_R_PWM);
    OUTPUT(ED_PIN_MOTOR_L_PWM);
    OUTPUT(ED_PIN_MOTOR_R_PWM);
    dir_set(0, 0);
    dir_set(1, 0);
    OUTPUT(ED_PIN_MOTOR_L_DIR);
    OUTPUT(ED_PIN_MOTOR_R_DIR);
    LOW(ED_PIN_TRIG_A);
    LOW(ED_PIN_TRIG_B);
    LOW(ED_PIN_TRIG_C);
    OUTPUT(ED_PIN_TRIG_A);
    OUTPUT(ED_PIN_TRIG_B);
    OUTPUT(ED_PIN_TRIG_C);
    LOW(ED_PIN_LED);
    OUTPUT(ED_PIN_LED);
    /* Echo pins are inputs with pull-ups (PORT bit set): an HC-SR04 drives
     * its line low and high, an absent one leaves it high, never floating. */
    HIGH(ED_PIN_ECHO0);
    HIGH(ED_PIN_ECHO1);
    HIGH(ED_PIN_ECHO2);
    HIGH(ED_PIN_ECHO3);
    HIGH(ED_PIN_ECHO4);
    HIGH(ED_PIN_ECHO5);
    HIGH(ED_PIN_ECHO6);
}

static void echo_interrupts_init(void)
{
    PCMSK_R(ED_PIN_ECHO0) |= MASK(ED_PIN_ECHO0);
    PCMSK_R(ED_PIN_ECHO1) |= MASK(ED_PIN_ECHO1);
    PCMSK_R(ED_PIN_ECHO2) |= MASK(ED_PIN_ECHO2);
    PCMSK_R(ED_PIN_ECHO3) |= MASK(ED_PIN_ECHO3);
    PCMSK_R(ED_PIN_ECHO4) |= MASK(ED_PIN_ECHO4);
    PCMSK_R(ED_PIN_ECHO5) |= MASK(ED_PIN_ECHO5);
    PCMSK_R(ED_PIN_ECHO6) |= MASK(ED_PIN_ECHO6);
    echo_prev = board_echo_levels();
    PCICR = (uint8_t)(_BV(ED_PIN_PORT(ED_PIN_ECHO0)) | _BV(ED_PIN_PORT(ED_PIN_ECHO1)) |
                      _BV(ED_PIN_PORT(ED_PIN_ECHO2)) | _BV(ED_PIN_PORT(ED_PIN_ECHO3)) |
                      _BV(ED_PIN_PORT(ED_PIN_ECHO4)) | _BV(ED_PIN_PORT(ED_PIN_ECHO5)) |
                      _BV(ED_PIN_PORT(ED_PIN_ECHO6)));
}

void board_init(void)
{
    cli();
    pins_init();
    /* Timer1, fast PWM mode 14 (WGM13..10 = 1110, TOP = ICR1), clk/8: one
     * cycle and one overflow interrupt per 1 ms; outputs connected per
     * channel in pwm_set. */
    TCCR1A = _BV(WGM11);
    ATOMIC_BLOCK(ATOMIC_RESTORESTATE)
    {
        ICR1 = (uint16_t)(ED_PWM_STEPS - 1u);
        TCNT1 = 0;
    }
    TCCR1B = _BV(WGM13) | _BV(WGM12) | _BV(CS11);
    TIMSK1 = _BV(TOIE1);
    /* UART0: double speed, ED_UART_UBRR (board_config.h), 8N1, receive interrupt on. */
    UCSR0A = _BV(U2X0);
    UBRR0 = (uint16_t)ED_UART_UBRR;
    UCSR0C = _BV(UCSZ01) | _BV(UCSZ00);
    UCSR0B = _BV(RXEN0) | _BV(TXEN0) | _BV(RXCIE0);
    echo_interrupts_init();
    sei();
    wdt_enable(ED_WDT_PRESCALE);
}

void board_watchdog_kick(void)
{
    wdt_reset();
}

void board_idle(void)
{
    set_sleep_mode(SLEEP_MODE_IDLE); /* timers and UART keep running */
    sleep_mode();
}

#ifdef ECHODRIVE_TEST_STALL
void board_test_block_interrupts(uint16_t us)
{
    ATOMIC_BLOCK(ATOMIC_RESTORESTATE)
    {
        for (uint16_t i = 0; i < us / 100u; i++)
            _delay_us(100);
    }
}
#endif
