/*
 * Timer1 as the ATmega328P datasheet has it, where simavr 1.6 differs.
 *
 * Mode 14: simavr declares it phase-correct PWM (later versions fix this;
 * the datasheet's mode 14 is fast PWM with TOP = ICR1), and in that mode it
 * never applies a new OCR1A/OCR1B, so the outputs would keep the duty of
 * the first configuration. The harness declares it as the datasheet does.
 *
 * The 16-bit registers ("Accessing 16-bit Registers"): one TEMP byte shared
 * by TCNT1, OCR1A, OCR1B and ICR1.
 * Writing a high byte stores it in TEMP; writing the low byte writes both
 * bytes at once, the high one from TEMP. Reading TCNT1L or ICR1L copies the
 * high byte into TEMP; reading the high byte returns TEMP. simavr 1.6 stores
 * each byte as it is written, so a write torn by an interrupt that reads
 * TCNT1 in between cannot go wrong there; with this model it goes wrong as
 * on the chip, and each such write is reported:
 *
 *   W t_us reg written committed   a 16-bit write of reg (0 TCNT1, 1 ICR1,
 *                                  2 OCR1A, 3 OCR1B) got the high byte
 *                                  committed, not the one written
 *   K t_us reg                     the race probe fired: an echo edge at
 *                                  the high-byte store of reg
 *
 * The probe (world record K, fil_main.c) makes the race happen on purpose:
 * at the next high-byte store of OCR1A or OCR1B it raises an echo line, so
 * the pin-change interrupt runs right after that store unless interrupts
 * are off.
 */
#include <stdio.h>
#include <string.h>

#include <avr_timer.h>
#include <sim_cycle_timers.h>
#include <sim_io.h>

#include "fil.h"

/* Data-space addresses, low byte, high byte one above ("Register Summary"). */
static const avr_io_addr_t low_addr[4] = {0x84, 0x86, 0x88, 0x8A}; /* TCNT1L ICR1L OCR1AL OCR1BL */
#define REG_OCR1A 2
#define PROBE_PULSE_US 20u /* [us] the probe's echo pulse */

/* simavr's own handlers of the low bytes, called after TEMP is committed. */
static avr_io_write_t low_write[4];
static void *low_write_param[4];
static avr_io_read_t low_read[4];
static void *low_read_param[4];

static int reg_of(avr_io_addr_t addr)
{
    return (addr - 0x84) / 2;
}

static unsigned long long now_us(avr_t *avr)
{
    return (unsigned long long)(avr->cycle / FIL_CYCLES_PER_US);
}

static avr_cycle_count_t probe_end(avr_t *avr, avr_cycle_count_t when, void *param)
{
    struct fil *f = param;
    (void)avr;
    (void)when;
    fil_sonar_line(f, (uint8_t)f->timer16.probe_sensor, 0);
    f->timer16.probe_sensor = -1;
    return 0;
}

static void write_high(avr_t *avr, avr_io_addr_t addr, uint8_t v, void *param)
{
    struct fil *f = param;
    struct fil_timer16 *t = &f->timer16;
    int reg = reg_of(addr);
    t->temp = v;
    t->written_high[reg] = v;
    if (reg >= REG_OCR1A && t->probe_sensor >= 0 && !avr_cycle_timer_status(avr, probe_end, f)) {
        printf("K %llu %d\n", now_us(avr), reg);
        fil_sonar_line(f, (uint8_t)t->probe_sensor, 1); /* the interrupt is pending now */
        avr_cycle_timer_register_usec(avr, PROBE_PULSE_US, probe_end, f);
    }
}

static void write_low(avr_t *avr, avr_io_addr_t addr, uint8_t v, void *param)
{
    struct fil *f = param;
    struct fil_timer16 *t = &f->timer16;
    int reg = reg_of(addr);
    if (t->temp != t->written_high[reg]) {
        t->torn++;
        printf("W %llu %d %u %u\n", now_us(avr), reg, (unsigned)t->written_high[reg],
               (unsigned)t->temp);
    }
    avr->data[addr + 1] = t->temp;
    if (low_write[reg])
        low_write[reg](avr, addr, v, low_write_param[reg]);
    else
        avr->data[addr] = v;
}

static uint8_t read_low(avr_t *avr, avr_io_addr_t addr, void *param)
{
    struct fil *f = param;
    int reg = reg_of(addr);
    uint8_t v = low_read[reg] ? low_read[reg](avr, addr, low_read_param[reg]) : avr->data[addr];
    f->timer16.temp = avr->data[addr + 1];
    return v;
}

static uint8_t read_high(avr_t *avr, avr_io_addr_t addr, void *param)
{
    struct fil *f = param;
    (void)addr;
    (void)avr;
    return f->timer16.temp;
}

static void fix_mode14(avr_t *avr)
{
    for (avr_io_t *io = avr->io_port; io; io = io->next) {
        avr_timer_t *t = (avr_timer_t *)io; /* the io module is the timer's first member */
        if (io->kind && !strcmp(io->kind, "timer") && t->name == '1')
            t->wgm_op[14] = (avr_timer_wgm_t)AVR_TIMER_WGM_ICFASTPWM();
    }
}

void fil_timer1_attach(struct fil *f)
{
    avr_t *avr = f->avr;
    fix_mode14(avr);
    f->timer16.probe_sensor = -1;
    for (int reg = 0; reg < 4; reg++) {
        avr_io_addr_t lo = low_addr[reg];
        int io = AVR_DATA_TO_IO(lo);
        low_write[reg] = avr->io[io].w.c; /* replaced, not chained: TEMP goes first */
        low_write_param[reg] = avr->io[io].w.param;
        avr->io[io].w.c = write_low;
        avr->io[io].w.param = f;
        avr_register_io_write(avr, lo + 1, write_high, f);
        if (reg < REG_OCR1A) { /* OCR1A/B reads do not go through TEMP */
            low_read[reg] = avr->io[io].r.c;
            low_read_param[reg] = avr->io[io].r.param;
            avr->io[io].r.c = read_low;
            avr->io[io].r.param = f;
            avr_register_io_read(avr, lo + 1, read_high, f);
        }
    }
}
