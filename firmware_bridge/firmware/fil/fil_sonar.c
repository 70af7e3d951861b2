/*
 * The harness's seven HC-SR04s on the firmware's trigger and echo pins
 * (pins from board_config.h, firing slots from device.h), and the echo
 * lines themselves: a module drives its line low, and high for an echo;
 * a line with no module on it reads the AVR's pull-up if the firmware
 * enabled it, and otherwise floats, picking up the left motor's PWM as a
 * loose wire beside the motor leads would.
 *
 * simavr raises an input pin with its PORT bit on every write of the port
 * (its model of a pull-up); the lines a module drives are declared to it as
 * externally driven (AVR_IOCTL_IOPORT_SET_EXTERNAL), so such a write keeps
 * the module's level. Echo pins are filtered IRQs: only a change of level
 * raises a pin-change interrupt, as on the chip.
 */
#include <stdio.h>

#include <avr_ioport.h>
#include <avr_timer.h>
#include <sim_cycle_timers.h>
#include <sim_io.h>
#include <sim_irq.h>

#include "device.h"
#include "fil.h"

/* HC-SR04 (datasheet): after the trigger the module sends an 8-cycle 40 kHz
 * burst and then raises the echo line, about 0.5 ms after the trigger's
 * falling edge on common modules; with no echo it drops the line after
 * about 38 ms. */
#define ECHO_DELAY_US 500u
#define NO_ECHO_PULSE_US 38000u
/* Trigger pulses are accepted from 9.5 us: the firmware's 10 us pulse,
 * less what the cycle counts of the pin writes may shave off. */
#define MIN_TRIGGER_CYCLES (ED_TRIG_PULSE_US * FIL_CYCLES_PER_US - FIL_CYCLES_PER_US / 2)

struct echo_pulse {
    struct fil *f;
    uint8_t sensor, high;
    avr_cycle_count_t width; /* [cycles] */
};

struct trig_hook {
    struct fil *f;
    uint8_t slot;
};

static struct echo_pulse pulses[ED_NUM_SENSORS];
static struct trig_hook trig_hooks[ED_SLOTS];
static const uint8_t slot_sensors[ED_SLOTS] = ED_SLOT_SENSORS;
static const int echo_pins[ED_NUM_SENSORS] = ED_ECHO_PINS;

static avr_irq_t *pin_irq(avr_t *avr, int pin)
{
    return avr_io_getirq(avr, AVR_IOCTL_IOPORT_GETIRQ(ED_PIN_PORT_LETTER(pin)), ED_PIN_BIT(pin));
}

static uint8_t port_of(uint8_t sensor)
{
    return (uint8_t)ED_PIN_PORT(echo_pins[sensor]);
}

static uint8_t mask_of(uint8_t sensor)
{
    return (uint8_t)(1u << ED_PIN_BIT(echo_pins[sensor]));
}

static int unplugged(const struct fil_sonar *s, uint8_t sensor)
{
    return s->range_mm[sensor] == FIL_RANGE_UNPLUGGED;
}

/* The firmware has the pin's pull-up on: an input with its PORT bit set
 * (PINx, DDRx, PORTx at 0x23 + 3 * port, "Register Summary"). */
static int pulled_up(struct fil *f, uint8_t sensor)
{
    uint8_t port = port_of(sensor), m = mask_of(sensor);
    const uint8_t *data = f->avr->data;
    return !(data[0x24 + 3 * port] & m) && (data[0x25 + 3 * port] & m);
}

/* Tell simavr which of a port's lines a module drives, and to what. */
static void publish(struct fil *f, uint8_t port)
{
    avr_ioport_external_t e = {
        .name = (unsigned long)('B' + port), .mask = f->sonar.driven[port],
        .value = f->sonar.level[port],
    };
    avr_ioctl(f->avr, AVR_IOCTL_IOPORT_SET_EXTERNAL('B' + port), &e);
}

void fil_sonar_line(struct fil *f, uint8_t sensor, uint8_t level)
{
    struct fil_sonar *s = &f->sonar;
    uint8_t port = port_of(sensor), m = mask_of(sensor);
    if (unplugged(s, sensor)) {
        s->driven[port] &= (uint8_t)~m;
        level = (uint8_t)pulled_up(f, sensor);
    } else {
        s->driven[port] |= m;
    }
    s->level[port] = (uint8_t)(level ? s->level[port] | m : s->level[port] & ~m);
    publish(f, port);
    avr_raise_irq(s->echo[sensor], level);
}

/* Echo pulse width for a range [mm] as the sensor model has it: whole
 * centimetres at 58 us each, placed mid-centimetre so that the firmware's
 * timing jitter of a few us cannot move it to a neighbour. */
static avr_cycle_count_t echo_width(uint16_t mm)
{
    uint32_t us = NO_ECHO_PULSE_US;
    if (mm == FIL_RANGE_LONG_NO_ECHO) {
        us = FIL_LONG_NO_ECHO_US;
    } else if (mm < FIL_RANGE_LONG_NO_ECHO) {
        us = (uint32_t)(mm / 10u) * ED_US_PER_CM + ED_US_PER_CM / 2u;
        if (us > NO_ECHO_PULSE_US)
            us = NO_ECHO_PULSE_US;
    }
    return (avr_cycle_count_t)us * FIL_CYCLES_PER_US;
}

static avr_cycle_count_t echo_edge(avr_t *avr, avr_cycle_count_t when, void *param)
{
    struct echo_pulse *p = param;
    struct fil_sonar *s = &p->f->sonar;
    (void)avr;
    if (!p->high) {
        p->high = 1;
        fil_sonar_line(p->f, p->sensor, 1);
        return when + p->width;
    }
    p->high = 0;
    s->busy &= (uint8_t)~(1u << p->sensor);
    if (s->range_mm[p->sensor] != FIL_RANGE_STUCK_HIGH)
        fil_sonar_line(p->f, p->sensor, 0);
    return 0;
}

static void trigger_changed(avr_irq_t *irq, uint32_t value, void *param)
{
    struct trig_hook *h = param;
    struct fil *f = h->f;
    struct fil_sonar *s = &f->sonar;
    avr_cycle_count_t now = f->avr->cycle;
    uint8_t bit = (uint8_t)(1u << h->slot);
    (void)irq;
    if (value & 1) {
        s->trig_rise[h->slot] = now;
        s->trig_high |= bit;
        return;
    }
    if (!(s->trig_high & bit))
        return; /* the pin's first write at boot, not the end of a pulse */
    s->trig_high &= (uint8_t)~bit;
    if (now - s->trig_rise[h->slot] < MIN_TRIGGER_CYCLES) {
        s->short_triggers++;
        return;
    }
    printf("T %llu %u\n", (unsigned long long)(now / FIL_CYCLES_PER_US), (unsigned)h->slot);
    for (uint8_t i = 0; i < ED_NUM_SENSORS; i++) {
        uint16_t mm = s->range_mm[i];
        bit = (uint8_t)(1u << i);
        if (!(slot_sensors[h->slot] & bit) || (s->busy & bit) || unplugged(s, i) ||
            mm == FIL_RANGE_STUCK_HIGH)
            continue; /* not in this slot, busy or no module to hear it */
        s->pings++;
        if (mm == FIL_RANGE_ABSENT)
            continue; /* the module missed this trigger: no pulse */
        pulses[i].high = 0;
        pulses[i].width = echo_width(mm);
        s->busy |= bit;
        avr_cycle_timer_register(f->avr, (avr_cycle_count_t)ECHO_DELAY_US * FIL_CYCLES_PER_US,
                                 echo_edge, &pulses[i]);
    }
}

/* A floating line follows the left motor's PWM output, coupled from its leads. */
static void pwm_noise(avr_irq_t *irq, uint32_t value, void *param)
{
    struct fil *f = param;
    (void)irq;
    for (uint8_t i = 0; i < ED_NUM_SENSORS; i++)
        if (unplugged(&f->sonar, i) && !pulled_up(f, i))
            avr_raise_irq(f->sonar.echo[i], value & 1u);
}

void fil_sonar_set(struct fil *f, const uint16_t range_mm[ED_NUM_SENSORS])
{
    struct fil_sonar *s = &f->sonar;
    for (uint8_t i = 0; i < ED_NUM_SENSORS; i++) {
        uint16_t was = s->range_mm[i];
        s->range_mm[i] = range_mm[i];
        if (range_mm[i] == was || (s->busy & (1u << i)))
            continue; /* a pulse in flight ends as it began */
        /* Plugged in or out, stuck or freed: the line takes its new level. */
        if (range_mm[i] == FIL_RANGE_UNPLUGGED || was == FIL_RANGE_UNPLUGGED ||
            range_mm[i] == FIL_RANGE_STUCK_HIGH || was == FIL_RANGE_STUCK_HIGH)
            fil_sonar_line(f, i, range_mm[i] == FIL_RANGE_STUCK_HIGH);
    }
}

void fil_sonar_attach(struct fil *f)
{
    static const int trig_pins[ED_SLOTS] = ED_TRIG_PINS;
    for (uint8_t i = 0; i < ED_NUM_SENSORS; i++) {
        f->sonar.echo[i] = pin_irq(f->avr, echo_pins[i]);
        f->sonar.echo[i]->flags |= IRQ_FLAG_FILTERED;
        f->sonar.range_mm[i] = FIL_RANGE_NO_ECHO;
        pulses[i] = (struct echo_pulse){.f = f, .sensor = i};
        fil_sonar_line(f, i, 0);
    }
    for (uint8_t s = 0; s < ED_SLOTS; s++) {
        trig_hooks[s] = (struct trig_hook){f, s};
        avr_irq_register_notify(pin_irq(f->avr, trig_pins[s]), trigger_changed, &trig_hooks[s]);
    }
    avr_irq_register_notify(
        avr_io_getirq(f->avr, AVR_IOCTL_TIMER_GETIRQ('1'), TIMER_IRQ_OUT_COMP + AVR_TIMER_COMPA),
        pwm_noise, f);
}

/* After an AVR reset: the modules' pulses in flight are gone with the
 * cycle timers; the modules drive their lines low (or stuck high) again. */
void fil_sonar_reset(struct fil *f)
{
    for (uint8_t i = 0; i < ED_NUM_SENSORS; i++) {
        pulses[i].high = 0;
        fil_sonar_line(f, i, f->sonar.range_mm[i] == FIL_RANGE_STUCK_HIGH);
    }
    f->sonar.busy = 0;
    f->sonar.trig_high = 0;
}
