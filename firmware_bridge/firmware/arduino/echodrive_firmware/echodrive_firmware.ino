/*
 * echodrive car controller, for the Arduino IDE (Uno or Nano, ATmega328P at 16 MHz).
 *
 * The firmware is the plain C of firmware_bridge/firmware/src; `make arduino`
 * in firmware_bridge/firmware copies it into src/ next to this file (without
 * make: copy the .c and .h files of that src folder, all but main.c). Then
 * open this sketch, pick Tools > Board > Arduino Uno and upload. Wiring and
 * the rest: docs/firmware.md.
 *
 * The firmware owns UART0, Timer1 (its clock and the motor PWM on D9/D10)
 * and the pin-change interrupts: do not use Serial, analogWrite, tone or
 * Servo in this sketch.
 */
#include "src/app.h"

void setup()
{
    ed_app_setup();
}

void loop()
{
    ed_app_poll();
}
