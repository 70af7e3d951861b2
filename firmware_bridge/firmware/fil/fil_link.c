/*
 * The harness's serial port: a pty whose slave the car computer opens as
 * it would the board's USB serial port, bridged to the AVR's UART0.
 *
 * A USB-serial bridge passes the board's bytes only while the port is
 * open and drops the rest; so does the harness. Presence comes from the
 * master: reads fail with EIO while nobody has the slave open. On Linux
 * that holds only once the slave has been opened and closed: the master of
 * a slave never opened reads EAGAIN, as with a host there. So the harness
 * opens the slave once itself (to make it raw) and closes it before it
 * announces the port; from then on EAGAIN means a host.
 */
#define _GNU_SOURCE
#include <errno.h>
#include <fcntl.h>
#include <poll.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <termios.h>
#include <time.h>
#include <unistd.h>

#include <avr_uart.h>
#include <sim_cycle_timers.h>
#include <sim_io.h>
#include <sim_irq.h>
#include <sim_regbit.h>

#include "fil.h"

long fil_now_ms(void)
{
    struct timespec ts;
    clock_gettime(CLOCK_MONOTONIC, &ts);
    return ts.tv_sec * 1000L + ts.tv_nsec / 1000000L;
}

static void uart_out(avr_irq_t *irq, uint32_t value, void *param)
{
    struct fil *f = param;
    struct fil_link *l = &f->link;
    uint8_t b = (uint8_t)value;
    (void)irq;
    /* A host joins the stream at a frame boundary: with the first byte of a
     * frame, or with the delimiter that ends the frame it came in on. */
    if (!l->joined && (b == 0 || (l->frame_len == 0 && !l->frame_over)) && fil_link_hears(f))
        l->joined = 1;
    if (l->joined && l->txq_len < sizeof l->txq)
        l->txq[l->txq_len++] = b;
    fil_wire_from_avr(f, b);
}

/* --uart line: the ATmega328P keeps two received bytes in UDR0's buffer and a
 * third in its shift register (datasheet "Receiving Frames"); simavr keeps
 * up to 64 and delivers one per byte time, so a byte that finds three there
 * is lost, and DOR0 tells the firmware so. */
#define LINE_RX_HELD_BYTES 3u

static unsigned held_bytes(const avr_uart_t *uart)
{
    const uart_fifo_t *q = &uart->input;
    return (unsigned)((q->write + uart_fifo_fifo_size) - q->read) & (uart_fifo_fifo_size - 1u);
}

static avr_cycle_count_t line_byte(avr_t *avr, avr_cycle_count_t when, void *param)
{
    struct fil *f = param;
    struct fil_link *l = &f->link;
    avr_uart_t *uart = l->uart;
    if (!l->rxq_len) {
        l->pumping = 0;
        return 0;
    }
    uint8_t b = l->rxq[l->rxq_head++];
    if (--l->rxq_len == 0)
        l->rxq_head = 0;
    if (held_bytes(uart) >= LINE_RX_HELD_BYTES) {
        avr_regbit_setto(avr, uart->dor, 1);
        l->overrun_bytes++;
        printf("O %llu %lu\n", (unsigned long long)(when / FIL_CYCLES_PER_US),
               (unsigned long)l->overrun_bytes);
    } else {
        fil_wire_to_avr(f, b);
        avr_raise_irq(l->uart_in, b);
    }
    return when + uart->cycles_per_byte;
}

void fil_link_push(struct fil *f)
{
    struct fil_link *l = &f->link;
    if (l->line_rate) { /* the byte clock delivers them, flow control or not */
        if (l->rxq_len && !l->pumping && l->xon) {
            l->pumping = 1;
            avr_cycle_timer_register(f->avr, ((avr_uart_t *)l->uart)->cycles_per_byte, line_byte,
                                     f);
        }
        return;
    }
    while (l->xon && l->rxq_len) {
        uint8_t b = l->rxq[l->rxq_head++];
        l->rxq_len--;
        fil_wire_to_avr(f, b);
        avr_raise_irq(l->uart_in, b); /* may call uart_xoff() */
    }
    if (!l->rxq_len)
        l->rxq_head = 0;
}

static void uart_xon(avr_irq_t *irq, uint32_t value, void *param)
{
    struct fil *f = param;
    (void)irq;
    (void)value;
    f->link.xon = 1;
    fil_link_push(f);
}

static void uart_xoff(avr_irq_t *irq, uint32_t value, void *param)
{
    struct fil *f = param;
    (void)irq;
    if (value)
        f->link.xon = 0;
}

int fil_link_open(struct fil *f, const char *symlink_path)
{
    struct fil_link *l = &f->link;
    struct termios t;
    int master = posix_openpt(O_RDWR | O_NOCTTY);
    if (master < 0 || grantpt(master) || unlockpt(master))
        return -1;
    const char *name = ptsname(master);
    /* Opened and closed once: see the file comment. */
    int slave = name ? open(name, O_RDWR | O_NOCTTY) : -1;
    if (slave < 0)
        return -1;
    if (tcgetattr(slave, &t) == 0) {
        cfmakeraw(&t);
        tcsetattr(slave, TCSANOW, &t);
    }
    close(slave);
    fcntl(master, F_SETFL, fcntl(master, F_GETFL) | O_NONBLOCK);
    l->master = master;
    snprintf(l->path, sizeof l->path, "%s", name);
    l->symlink[0] = '\0';
    if (symlink_path) {
        char tmp[300];
        snprintf(tmp, sizeof tmp, "%s.%d.tmp", symlink_path, (int)getpid());
        unlink(tmp);
        if (symlink(name, tmp) || rename(tmp, symlink_path))
            return -1;
        snprintf(l->symlink, sizeof l->symlink, "%s", symlink_path);
        snprintf(l->path, sizeof l->path, "%s", symlink_path);
    }
    return 0;
}

/* simavr's UART0 (the io module is the uart's first member). */
static avr_uart_t *uart0(avr_t *avr)
{
    for (avr_io_t *io = avr->io_port; io; io = io->next)
        if (io->kind && !strcmp(io->kind, "uart") && ((avr_uart_t *)io)->name == '0')
            return (avr_uart_t *)io;
    return NULL;
}

void fil_link_attach(struct fil *f, int line_rate)
{
    struct fil_link *l = &f->link;
    uint32_t flags = 0;
    l->uart = uart0(f->avr);
    l->line_rate = line_rate && l->uart;
    /* No console echo of the UART, no wall-clock sleeps when it is polled. */
    avr_ioctl(f->avr, AVR_IOCTL_UART_GET_FLAGS('0'), &flags);
    flags &= ~(uint32_t)(AVR_UART_FLAG_STDIO | AVR_UART_FLAG_POLL_SLEEP);
    avr_ioctl(f->avr, AVR_IOCTL_UART_SET_FLAGS('0'), &flags);
    avr_irq_register_notify(avr_io_getirq(f->avr, AVR_IOCTL_UART_GETIRQ('0'), UART_IRQ_OUTPUT),
                            uart_out, f);
    avr_irq_register_notify(avr_io_getirq(f->avr, AVR_IOCTL_UART_GETIRQ('0'), UART_IRQ_OUT_XON),
                            uart_xon, f);
    avr_irq_register_notify(avr_io_getirq(f->avr, AVR_IOCTL_UART_GETIRQ('0'), UART_IRQ_OUT_XOFF),
                            uart_xoff, f);
    l->uart_in = avr_io_getirq(f->avr, AVR_IOCTL_UART_GETIRQ('0'), UART_IRQ_INPUT);
    l->host = 0;
    l->joined = 0;
    l->xon = 0; /* until the firmware enables its receiver */
    ed_decoder_init(&l->host_rx);
    ed_decoder_init(&l->host_peek);
    l->answered = 0;
}

/* After an AVR reset: bytes in flight are lost and the receiver is off
 * until the firmware enables it again. */
void fil_link_reset(struct fil *f)
{
    struct fil_link *l = &f->link;
    l->rxq_len = l->rxq_head = 0;
    l->frame_len = l->frame_over = 0;
    l->xon = 0;
    l->pumping = 0; /* the reset cleared its cycle timer */
    ed_decoder_reset(&l->host_rx);
}

/* Look for the answer to the last sensor frame among bytes just read. */
static void peek(struct fil_link *l, const uint8_t *p, size_t n)
{
    struct ed_message m;
    for (size_t i = 0; i < n; i++)
        if (ed_decoder_feed(&l->host_peek, p[i], &m) && m.type == ED_MOTOR_COMMAND &&
            m.u.motor.answers_seq == l->last_sensor_seq)
            l->answered = 1;
}

static void enqueue(struct fil_link *l, const uint8_t *p, size_t n)
{
    if (l->rxq_head + l->rxq_len + n > sizeof l->rxq) {
        memmove(l->rxq, l->rxq + l->rxq_head, l->rxq_len);
        l->rxq_head = 0;
    }
    if (n > sizeof l->rxq - l->rxq_len) {
        fprintf(stderr, "fil: host sent more than %zu bytes ahead, dropped %zu\n",
                sizeof l->rxq, n);
        return;
    }
    memcpy(l->rxq + l->rxq_head + l->rxq_len, p, n);
    l->rxq_len += n;
}

int fil_link_hears(struct fil *f)
{
    return f->link.host && fil_now_ms() >= f->link.settled_ms;
}

int fil_link_poll(struct fil *f)
{
    struct fil_link *l = &f->link;
    uint8_t buf[1024];
    int present = 0, heard = fil_link_hears(f);
    for (;;) {
        ssize_t n = read(l->master, buf, sizeof buf);
        if (n > 0) {
            present = 1;
            enqueue(l, buf, (size_t)n);
            peek(l, buf, (size_t)n);
            continue;
        }
        if (n < 0 && errno == EINTR)
            continue;
        present = n < 0 && (errno == EAGAIN || errno == EWOULDBLOCK);
        break; /* EIO: no host has the slave open */
    }
    if (present != l->host) {
        l->host = present;
        l->joined = 0;
        if (present)
            l->settled_ms = fil_now_ms() + FIL_HOST_SETTLE_MS;
        else
            l->txq_len = 0; /* a bridge drops what nobody reads; what the host sent still arrives */
    }
    if (fil_link_hears(f) != heard)
        fil_wire_presence(f, !heard);
    return l->answered;
}

void fil_link_flush(struct fil *f)
{
    struct fil_link *l = &f->link;
    size_t done = 0;
    while (done < l->txq_len) {
        ssize_t n = write(l->master, l->txq + done, l->txq_len - done);
        if (n > 0) {
            done += (size_t)n;
            continue;
        }
        if (n < 0 && errno == EINTR)
            continue;
        if (n < 0 && errno != EAGAIN && errno != EWOULDBLOCK)
            done = l->txq_len; /* the host went away: a UART's bytes would be lost too */
        break;
    }
    memmove(l->txq, l->txq + done, l->txq_len - done);
    l->txq_len -= done;
}

int fil_link_wait_frame(struct fil *f, int timeout_ms)
{
    long deadline = fil_now_ms() + timeout_ms;
    for (;;) {
        if (fil_link_poll(f))
            return 1;
        long left = deadline - fil_now_ms();
        if (!f->link.host || left <= 0)
            return 0;
        struct pollfd p = {.fd = f->link.master, .events = POLLIN};
        poll(&p, 1, (int)left);
    }
}

int fil_link_wait_host(struct fil *f, int present, int timeout_ms)
{
    long deadline = fil_now_ms() + timeout_ms;
    for (;;) {
        fil_link_poll(f);
        if (present ? fil_link_hears(f) : !f->link.host)
            return 1;
        long left = deadline - fil_now_ms();
        if (left <= 0)
            return 0;
        /* poll() on the master does not report a host arriving: look again in 2 ms. */
        struct timespec nap = {.tv_sec = 0, .tv_nsec = 2000000L};
        nanosleep(&nap, NULL);
    }
}

void fil_link_close(struct fil *f)
{
    if (f->link.symlink[0])
        unlink(f->link.symlink);
    if (f->link.master >= 0)
        close(f->link.master);
    f->link.master = -1;
}
