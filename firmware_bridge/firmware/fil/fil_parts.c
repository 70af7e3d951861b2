/*
 * The harness's motor meter: duty and direction of each motor channel read
 * back from its PWM and DIR pins (board_config.h). The HC-SR04s are in
 * fil_sonar.c.
 */
#include <stdio.h>

#include <avr_ioport.h>
#include <avr_timer.h>
#include <sim_cycle_timers.h>
#include <sim_irq.h>
#include <sim_io.h>

#include "device.h"
#include "fil.h"

/* Timer1's TCCR1A and its output-connect bits (ATmega328P "Register
 * Summary"): while COM1x1 is set the timer drives the PWM pin. */
#define TCCR1A_ADDR 0x80
#define COM1A1_MASK 0x80 /* OC1A: left motor */
#define COM1B1_MASK 0x20 /* OC1B: right motor */
/* M records: a channel moved by more than the meter's jitter, the few
 * cycles by which simavr may deliver a timer edge late (under 0.5 permille
 * of a 16,000-cycle PWM period). */
#define REPORT_STEP_PERMILLE 1.0

struct pin_hook {
    struct fil *f;
    uint8_t index;
};

static struct pin_hook pwm_hooks[2], dir_hooks[2];
static const uint8_t com_mask[2] = {COM1A1_MASK, COM1B1_MASK};

static avr_irq_t *pin_irq(avr_t *avr, int pin)
{
    return avr_io_getirq(avr, AVR_IOCTL_IOPORT_GETIRQ(ED_PIN_PORT_LETTER(pin)), ED_PIN_BIT(pin));
}

static double signed_duty(const struct fil_meter *m)
{
    return m->reverse && m->duty != 0.0 ? -m->duty : m->duty;
}

static void close_segment(struct fil_meter *m, avr_cycle_count_t now)
{
    if (m->level)
        m->integral += (double)(now - m->seg_start) * (m->reverse ? -1.0 : 1.0);
    m->seg_start = now;
}

/* An M record when a channel's duty or direction changed, stamped with the
 * time the new duty began (it is known only a cycle or two later). */
static void report(struct fil *f, avr_cycle_count_t at)
{
    double now[2] = {signed_duty(&f->meter[0]), signed_duty(&f->meter[1])};
    double d0 = now[0] - f->printed[0], d1 = now[1] - f->printed[1];
    if (d0 < REPORT_STEP_PERMILLE && d0 > -REPORT_STEP_PERMILLE && d1 < REPORT_STEP_PERMILLE &&
        d1 > -REPORT_STEP_PERMILLE && (now[0] != 0.0) == (f->printed[0] != 0.0) &&
        (now[1] != 0.0) == (f->printed[1] != 0.0))
        return;
    f->printed[0] = now[0];
    f->printed[1] = now[1];
    printf("M %llu %.1f %.1f\n", (unsigned long long)(at / FIL_CYCLES_PER_US), now[0], now[1]);
}

/* No edge for two PWM periods: the output is a constant level. */
static avr_cycle_count_t meter_idle(avr_t *avr, avr_cycle_count_t when, void *param)
{
    struct pin_hook *h = param;
    struct fil_meter *m = &h->f->meter[h->index];
    (void)avr;
    if (when - m->last_edge >= 2u * ED_PWM_PERIOD_CYCLES) {
        m->duty = m->level ? 1000.0 : 0.0;
        m->have_cycle = 0;
        report(h->f, m->last_edge); /* the level has held since its last edge */
    }
    return 0;
}

static void pwm_edge(struct pin_hook *h, uint32_t value)
{
    struct fil_meter *m = &h->f->meter[h->index];
    avr_cycle_count_t now = h->f->avr->cycle;
    uint8_t level = value & 1u;
    if (level == m->level)
        return;
    close_segment(m, now);
    m->level = level;
    m->last_edge = now;
    if (level) {
        if (m->have_cycle && now - m->last_rise <= 2u * ED_PWM_PERIOD_CYCLES) {
            double duty = 1000.0 * (double)(m->last_fall - m->last_rise) / (double)(now - m->last_rise);
            /* Two cycles alike: a new duty, not the odd cycle of a change. */
            if (duty - m->last_cycle < REPORT_STEP_PERMILLE && m->last_cycle - duty < REPORT_STEP_PERMILLE) {
                m->duty = duty;
                report(h->f, m->prev_rise); /* the first of the two began then */
            }
            m->last_cycle = duty;
        }
        m->prev_rise = m->last_rise;
        m->last_rise = now;
        m->have_cycle = 1;
    } else {
        m->last_fall = now;
        if (!m->have_cycle)
            m->duty = 0.0; /* a constant level ended: off until a cycle says otherwise */
    }
    avr_cycle_timer_register(h->f->avr, 2u * ED_PWM_PERIOD_CYCLES + 1u, meter_idle, h);
}

static int timer_drives(struct pin_hook *h)
{
    return (h->f->avr->data[TCCR1A_ADDR] & com_mask[h->index]) != 0;
}

/* simavr raises a port's pins with their PORT bits whenever the firmware
 * writes that port, even a PWM pin the timer owns; so the meter follows
 * the timer's output while it is connected, and the pin otherwise. */
static void pwm_pin_changed(avr_irq_t *irq, uint32_t value, void *param)
{
    (void)irq;
    if (!timer_drives(param))
        pwm_edge(param, value);
}

static void pwm_timer_changed(avr_irq_t *irq, uint32_t value, void *param)
{
    (void)irq;
    if (timer_drives(param))
        pwm_edge(param, value);
}

/* When the firmware disconnects a PWM output (TCCR1A's COM1x1 cleared), the
 * pin takes its PORT bit at once, as the datasheet says. simavr raises the
 * pin only when PORT itself changes, so the meter reads the level here. Its
 * pin IRQ is filtered and may hold the timer's last level, which would hide
 * the firmware's next PORT write of the other one: so the pin is raised to
 * its PORT bit too. */
static uint8_t tccr1a_shadow;
static void tccr1a_written(struct avr_t *avr, avr_io_addr_t addr, uint8_t v, void *param)
{
    static const int pwm_pins[2] = {ED_PIN_MOTOR_L_PWM, ED_PIN_MOTOR_R_PWM};
    (void)addr;
    (void)param;
    for (uint8_t ch = 0; ch < 2; ch++) {
        int pin = pwm_pins[ch];
        if ((tccr1a_shadow & com_mask[ch]) && !(v & com_mask[ch])) {
            uint8_t port = avr->data[0x25 + 3 * ED_PIN_PORT(pin)]; /* PORTx, "Register Summary" */
            uint8_t level = (port >> ED_PIN_BIT(pin)) & 1u;
            pwm_edge(&pwm_hooks[ch], level);
            avr_raise_irq(pin_irq(avr, pin), level);
        }
    }
    tccr1a_shadow = v;
}

static void dir_changed(avr_irq_t *irq, uint32_t value, void *param)
{
    struct pin_hook *h = param;
    struct fil_meter *m = &h->f->meter[h->index];
    avr_cycle_count_t now = h->f->avr->cycle;
    uint8_t reverse = (value & 1u) == ED_DIR_REVERSE_LEVEL;
    (void)irq;
    if (reverse == m->reverse)
        return;
    close_segment(m, now);
    m->reverse = reverse;
    /* The firmware turns a channel off to flip it: its duty is known again,
     * and reported, after two PWM cycles or as a constant level. */
    m->duty = 0.0;
    m->last_cycle = -1000.0;
}

/* The duty at the period's end: of the last complete PWM cycle (the duty
 * a command set shows within two cycles), or the constant level. */
void fil_meter_period(struct fil *f, avr_cycle_count_t now, double now_permille[2],
                      double mean_permille[2])
{
    for (int ch = 0; ch < 2; ch++) {
        struct fil_meter *m = &f->meter[ch];
        close_segment(m, now);
        double duty = m->duty;
        if (now - m->last_edge >= 2u * ED_PWM_PERIOD_CYCLES)
            duty = m->level ? 1000.0 : 0.0;
        else if (m->have_cycle && m->last_cycle >= 0.0)
            duty = m->last_cycle;
        now_permille[ch] = m->reverse && duty != 0.0 ? -duty : duty;
        mean_permille[ch] = 1000.0 * m->integral / (double)FIL_PERIOD_CYCLES;
        m->integral = 0.0;
    }
}

void fil_parts_attach(struct fil *f)
{
    static const int pwm_pins[2] = {ED_PIN_MOTOR_L_PWM, ED_PIN_MOTOR_R_PWM};
    static const int dir_pins[2] = {ED_PIN_MOTOR_L_DIR, ED_PIN_MOTOR_R_DIR};
    static const int timer_comp[2] = {AVR_TIMER_COMPA, AVR_TIMER_COMPB}; /* OC1A left, OC1B right */
    for (uint8_t ch = 0; ch < 2; ch++) {
        pwm_hooks[ch] = (struct pin_hook){f, ch};
        dir_hooks[ch] = (struct pin_hook){f, ch};
        avr_irq_register_notify(pin_irq(f->avr, pwm_pins[ch]), pwm_pin_changed, &pwm_hooks[ch]);
        if (ch == 0) /* after the timer's own handler, which stores the value */
            avr_register_io_write(f->avr, TCCR1A_ADDR, tccr1a_written, f);
        avr_irq_register_notify(avr_io_getirq(f->avr, AVR_IOCTL_TIMER_GETIRQ('1'),
                                              TIMER_IRQ_OUT_COMP + timer_comp[ch]),
                                pwm_timer_changed, &pwm_hooks[ch]);
        avr_irq_register_notify(pin_irq(f->avr, dir_pins[ch]), dir_changed, &dir_hooks[ch]);
    }
}

/* After an AVR reset the pins float; the board's pull-downs hold the motor
 * lines low. */
void fil_parts_reset(struct fil *f)
{
    static const int pwm_pins[2] = {ED_PIN_MOTOR_L_PWM, ED_PIN_MOTOR_R_PWM};
    static const int dir_pins[2] = {ED_PIN_MOTOR_L_DIR, ED_PIN_MOTOR_R_DIR};
    tccr1a_shadow = 0; /* the reset cleared TCCR1A */
    for (uint8_t ch = 0; ch < 2; ch++) {
        avr_raise_irq(pin_irq(f->avr, pwm_pins[ch]), 0);
        avr_raise_irq(pin_irq(f->avr, dir_pins[ch]), !ED_DIR_REVERSE_LEVEL);
        f->meter[ch].duty = 0.0;
        f->meter[ch].have_cycle = 0;
    }
    report(f, f->avr->cycle);
}
