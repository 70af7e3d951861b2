/*
 * Host test driver of the firmware's command rule (src/device.c on a fake
 * board). Reads one command per line on stdin and answers one line each, so
 * a test can run the command_rule scenarios of test_vectors.json:
 *
 *   reset                              -> ok            (power-on reset)
 *   sweep SEQ                          -> sent SEQ      (the next sweep goes out as SEQ)
 *   command ACTION SEQ ANSWERS L R     -> apply | ignored
 *
 * The fake board has no sensors wired (every ping misses) and a clock that
 * only the driver moves: a sweep runs the device's own schedule for 100 ms
 * of fake time until its SENSOR_RANGES frame is written. The firmware keeps
 * no DEVICE_STATUS field for why it ignored a command, so the driver tells
 * apply from ignored by the device's commands_ignored count.
 */
#include <stdio.h>
#include <string.h>

#include "board.h"
#include "codec.h"
#include "device.h"

#define STEP_US 500u /* [us] fake time per poll while a sweep runs */
#define TX_CAP 4096u

static uint32_t now_us;
static uint8_t rx[ED_MAX_FRAME_BYTES];
static uint8_t rx_len;
static uint8_t tx[TX_CAP];
static size_t tx_len;

void board_init(void) {}
uint8_t board_reset_flags(void) { return ED_RESET_POWER_ON; }
uint32_t board_micros(void) { return now_us; }
void board_trigger(uint8_t slot) { (void)slot; }
uint8_t board_echo_levels(void) { return 0; }
void board_echo_arm(uint8_t mask) { (void)mask; }
uint8_t board_echo_take(uint8_t sensor, uint32_t *rise_us, uint32_t *fall_us)
{
    (void)sensor;
    (void)rise_us;
    (void)fall_us;
    return 0;
}
void board_motors(int16_t left_permille, int16_t right_permille)
{
    (void)left_permille;
    (void)right_permille;
}
void board_led(uint8_t on) { (void)on; }
uint8_t board_uart_read(uint8_t *buf, uint8_t cap)
{
    uint8_t n = rx_len < cap ? rx_len : cap;
    memcpy(buf, rx, n);
    memmove(rx, rx + n, (size_t)(rx_len - n));
    rx_len = (uint8_t)(rx_len - n);
    return n;
}
uint8_t board_uart_write(const uint8_t *data, uint8_t n)
{
    if (tx_len + n > TX_CAP)
        tx_len = 0; /* only the latest frames matter here */
    memcpy(tx + tx_len, data, n);
    tx_len += n;
    return 1;
}
uint8_t board_take_rx_overflow(void) { return 0; }
void board_watchdog_kick(void) {}
void board_idle(void) {}

/* 1 if the bytes written since the last call hold a SENSOR_RANGES frame numbered seq. */
static int sent_sweep(struct ed_decoder *host, unsigned seq)
{
    struct ed_message m;
    int found = 0;
    for (size_t i = 0; i < tx_len; i++)
        if (ed_decoder_feed(host, tx[i], &m) && m.type == ED_SENSOR_RANGES && m.seq == seq)
            found = 1;
    tx_len = 0;
    return found;
}

int main(void)
{
    static struct ed_device d;
    static struct ed_decoder host;
    char line[256];
    ed_decoder_init(&host);
    ed_device_init(&d, now_us, ED_RESET_POWER_ON);
    while (fgets(line, sizeof line, stdin)) {
        unsigned seq, action, answers;
        int left, right;
        if (strncmp(line, "reset", 5) == 0) {
            ed_device_init(&d, now_us, ED_RESET_POWER_ON);
            printf("ok\n");
        } else if (sscanf(line, "sweep %u", &seq) == 1) {
            int sent = 0;
            d.sensor_seq = (uint8_t)seq; /* the vector's number for the next sweep */
            for (uint32_t t = 0; t <= 2 * ED_SWEEP_US && !sent; t += STEP_US) {
                now_us += STEP_US;
                ed_device_poll(&d);
                sent = sent_sweep(&host, seq);
            }
            printf(sent ? "sent %u\n" : "no sweep %u\n", seq);
        } else if (sscanf(line, "command %u %u %u %d %d", &action, &seq, &answers, &left,
                          &right) == 5) {
            struct ed_message m;
            uint32_t ignored = d.commands_ignored, received = d.commands_received;
            size_t n;
            m.type = ED_MOTOR_COMMAND;
            m.seq = (uint8_t)seq;
            m.u.motor.action = (uint8_t)action;
            m.u.motor.answers_seq = (uint8_t)answers;
            m.u.motor.left_permille = (int16_t)left;
            m.u.motor.right_permille = (int16_t)right;
            n = ed_encode(&m, rx, sizeof rx);
            rx_len = (uint8_t)n;
            ed_device_poll(&d);
            if (n == 0 || d.commands_received != received + 1)
                printf("not received\n");
            else
                printf(d.commands_ignored == ignored ? "apply\n" : "ignored\n");
            tx_len = 0;
        } else {
            printf("unknown command\n");
        }
        fflush(stdout);
    }
    return 0;
}
