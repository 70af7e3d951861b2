# echodrive firmware: ATmega328P (Arduino Uno/Nano) at 16 MHz, avr-gcc + avr-libc.
#
#   make                          firmware ELF and HEX in build/
#   make size                     flash and RAM use (avr-size)
#   make flash PORT=/dev/ttyACM0  upload through the board's bootloader (avrdude)
#   make fuses                    brown-out detection at 4.3 V (extended fuse 0xFC), through an
#                                 ISP programmer (FUSE_PROGRAMMER=usbasp, or stk500v1 for an
#                                 Arduino as ISP with FUSE_PORT=...); a bootloader cannot write fuses
#   make BAUD=115200              the UART at 115,200 bit/s (default 250,000), in build-115200/
#   make STALL_TEST=1             test build with the deliberate stall trigger, in build-stall/
#   make fil                      the simavr firmware-in-the-loop harness, build-host/fil_harness
#   make codec-test               the host-compiled codec test program, build-host/codec_vectors
#   make command-rule-test        the command rule on a fake board, build-host/command_rule
#   make arduino                  copy the sources into the Arduino sketch folder
#                                 (SKETCH_OUT=DIR: a copy of the whole sketch there)
#   make clean
#
# BUILD=DIR and HOST_BUILD=DIR put the outputs elsewhere (the tests do).

MCU := atmega328p
F_CPU := 16000000UL
# Uno (optiboot) uploads at 115200 bit/s; an old-bootloader Nano needs UPLOAD_BAUD=57600.
UPLOAD_BAUD ?= 115200
PROGRAMMER ?= arduino
PORT ?= /dev/ttyACM0
# Extended fuse: BODLEVEL = 100, brown-out reset at 4.3 V (typ., 4.1..4.5 V); the
# unused bits 7..3 read back as 1 (datasheet "Fuse Bits", "BODLEVEL Fuse Coding").
# The Uno ships with 0xFD, 2.7 V, below the 3.8 V a 16 MHz 328P needs.
EFUSE := 0xFC
FUSE_PROGRAMMER ?= usbasp
FUSE_PORT ?= usb

ifeq ($(STALL_TEST),1)
BUILD ?= build-stall
DEFS := -DECHODRIVE_TEST_STALL
else ifdef BAUD
BUILD ?= build-$(BAUD)
DEFS :=
else
BUILD ?= build
DEFS :=
endif
ifdef BAUD
DEFS += -DED_UART_BAUD=$(BAUD)UL
endif
HOST_BUILD ?= build-host

CC := avr-gcc
OBJCOPY := avr-objcopy
SIZE := avr-size
CFLAGS := -mmcu=$(MCU) -DF_CPU=$(F_CPU) $(DEFS) -std=c99 -Os -Wall -Wextra -Werror \
          -ffunction-sections -fdata-sections -mcall-prologues
LDFLAGS := -mmcu=$(MCU) -Wl,--gc-sections

SRC := src/main.c src/app.c src/device.c src/codec.c src/board_avr.c
HEADERS := $(wildcard src/*.h)
OBJ := $(patsubst src/%.c,$(BUILD)/%.o,$(SRC))
ELF := $(BUILD)/echodrive.elf

HOSTCC ?= gcc
HOST_CFLAGS := -std=c99 -Wall -Wextra -Werror -O2
SIMAVR_CFLAGS := $(patsubst -I%,-isystem %,$(shell pkg-config --cflags simavr))
SIMAVR_LIBS := $(shell pkg-config --libs simavr)
FIL_SRC := $(wildcard fil/*.c) src/codec.c
FIL_HEADERS := $(wildcard fil/*.h) src/codec.h src/device.h src/board_config.h

SKETCH := arduino/echodrive_firmware
SKETCH_OUT ?= $(SKETCH)
SKETCH_SRC := src/app.c src/app.h src/board.h src/board_avr.c src/board_config.h \
              src/codec.c src/codec.h src/device.c src/device.h

.PHONY: all size flash fuses fil codec-test command-rule-test arduino clean

all: $(ELF) $(BUILD)/echodrive.hex

$(BUILD)/%.o: src/%.c $(HEADERS) | $(BUILD)
	$(CC) $(CFLAGS) -c $< -o $@

$(ELF): $(OBJ)
	$(CC) $(LDFLAGS) $(OBJ) -o $@

$(BUILD)/echodrive.hex: $(ELF)
	$(OBJCOPY) -O ihex -R .eeprom $< $@

$(BUILD) $(HOST_BUILD):
	mkdir -p $@

size: $(ELF)
	$(SIZE) --format=avr --mcu=$(MCU) $(ELF)

flash: $(BUILD)/echodrive.hex
	avrdude -p m328p -c $(PROGRAMMER) -P $(PORT) -b $(UPLOAD_BAUD) -D -U flash:w:$<:i

fuses:
	avrdude -p m328p -c $(FUSE_PROGRAMMER) -P $(FUSE_PORT) -U efuse:w:$(EFUSE):m

fil: $(HOST_BUILD)/fil_harness

$(HOST_BUILD)/fil_harness: $(FIL_SRC) $(FIL_HEADERS) | $(HOST_BUILD)
	$(HOSTCC) -std=gnu99 -Wall -Wextra -Werror -O2 -Isrc $(SIMAVR_CFLAGS) $(FIL_SRC) \
	    -o $@ $(SIMAVR_LIBS)

codec-test: $(HOST_BUILD)/codec_vectors

$(HOST_BUILD)/codec_vectors: test/codec_vectors.c src/codec.c src/codec.h | $(HOST_BUILD)
	$(HOSTCC) $(HOST_CFLAGS) -Isrc test/codec_vectors.c src/codec.c -o $@

command-rule-test: $(HOST_BUILD)/command_rule

$(HOST_BUILD)/command_rule: test/command_rule.c src/device.c src/codec.c src/device.h src/codec.h \
                            src/board.h src/board_config.h | $(HOST_BUILD)
	$(HOSTCC) $(HOST_CFLAGS) -Isrc test/command_rule.c src/device.c src/codec.c -o $@

arduino: $(SKETCH_SRC)
	mkdir -p $(SKETCH_OUT)/src
	cp $(SKETCH_SRC) $(SKETCH_OUT)/src/
	[ "$(abspath $(SKETCH_OUT))" = "$(abspath $(SKETCH))" ] || cp $(SKETCH)/echodrive_firmware.ino $(SKETCH_OUT)/

clean:
	rm -rf build build-stall build-[0-9]* build-host $(SKETCH)/src
