# Bowden servo firmware for the ATmega328P (Arduino Uno / Nano), Debian's gcc-avr + avr-libc.
#
#   make                  build build/bowden_servo.{elf,hex} and print flash / RAM use
#   make flash PORT=/dev/ttyACM0 [PROGRAMMER=arduino] [UPLOAD_BAUD=115200]
#   make sim              test build (BSP_TEST_HOOKS) and the simavr harness bsv_sim
#   make host             libbsp_host.so: protocol + safety for the host-side tests
#   make cycles           time the FEEDBACK_N encoder and the safety tick in simavr (cycles)
#   make BUILD=/tmp/x ... put every output in another directory
#   make CHANNELS=6 ...   a board of 1..6 heater channels (default 1: the single-channel frames)
#
# Packages: gcc-avr avr-libc (firmware); simavr libsimavr-dev (sim); avrdude (flash).

MCU := atmega328p
F_CPU := 16000000UL
BUILD ?= build
CHANNELS ?= 1
PORT ?= /dev/ttyACM0
PROGRAMMER ?= arduino
# Uno (Optiboot) 115200; an old-bootloader Nano needs UPLOAD_BAUD=57600
UPLOAD_BAUD ?= 115200

# Limits checked after linking: the Uno's Optiboot takes 512 B of the 32 KiB flash; keep half
# of both memories free (RAM: .data + .bss, the rest is stack).
FLASH_LIMIT := 16384
RAM_LIMIT := 1024

CC := avr-gcc
OBJCOPY := avr-objcopy
SIZE := avr-size
HOSTCC ?= gcc

SRC := src/main.c src/bsp_protocol.c src/safety.c
HDR := $(wildcard src/*.h)
CFLAGS := -mmcu=$(MCU) -DF_CPU=$(F_CPU) -Os -std=gnu99 -Wall -Wextra -Werror \
          -ffunction-sections -fdata-sections -flto -DBSP_CHANNELS=$(CHANNELS)
LDFLAGS := -mmcu=$(MCU) -Wl,--gc-sections -flto

ELF := $(BUILD)/bowden_servo.elf
SIM_ELF := $(BUILD)/bowden_servo_sim.elf
SIM_HARNESS := $(BUILD)/bsv_sim
HOST_LIB := $(BUILD)/libbsp_host.so

.PHONY: all size flash sim host cycles clean FORCE

# CHANNELS of the last build in this directory: another value rebuilds everything.
STAMP := $(BUILD)/channels.stamp
$(STAMP): FORCE | $(BUILD)
	@echo $(CHANNELS) | cmp -s - $@ || echo $(CHANNELS) > $@

all: $(BUILD)/bowden_servo.hex size

$(BUILD):
	mkdir -p $(BUILD)

$(ELF): $(SRC) $(HDR) $(STAMP) | $(BUILD)
	$(CC) $(CFLAGS) $(SRC) $(LDFLAGS) -o $@

$(SIM_ELF): $(SRC) $(HDR) $(STAMP) | $(BUILD)
	$(CC) $(CFLAGS) -DBSP_TEST_HOOKS $(SRC) $(LDFLAGS) -o $@

$(BUILD)/bowden_servo.hex: $(ELF)
	$(OBJCOPY) -O ihex -R .eeprom $< $@

# Prints "flash: N bytes" and "ram: N bytes" (parsed by test/test_firmware.py) and fails the
# build above the limits.
size: $(ELF)
	@$(SIZE) -B $(ELF)
	@$(SIZE) -B $(ELF) | awk 'NR == 2 { flash = $$1 + $$2; ram = $$2 + $$3; \
	  printf "flash: %d bytes of 32768 (%.1f %%), limit $(FLASH_LIMIT)\n", flash, 100 * flash / 32768; \
	  printf "ram: %d bytes of 2048 (%.1f %%), limit $(RAM_LIMIT)\n", ram, 100 * ram / 2048; \
	  if (flash > $(FLASH_LIMIT) || ram > $(RAM_LIMIT)) { print "over the limits"; exit 1 } }'

flash: $(BUILD)/bowden_servo.hex
	avrdude -p m328p -c $(PROGRAMMER) -P $(PORT) -b $(UPLOAD_BAUD) -D -U flash:w:$<:i

sim: $(SIM_ELF) $(SIM_HARNESS)

$(SIM_HARNESS): sim/bsv_sim.c | $(BUILD)
	$(HOSTCC) -O2 -Wall -Wextra -o $@ $< -I/usr/include/simavr -lsimavr -lutil

host: $(HOST_LIB)

$(HOST_LIB): src/bsp_protocol.c src/safety.c $(HDR) $(STAMP) | $(BUILD)
	$(HOSTCC) -O2 -std=c99 -Wall -Wextra -Werror -fPIC -shared -DBSP_CHANNELS=$(CHANNELS) \
	  -o $@ src/bsp_protocol.c src/safety.c

# Cycle counts on the 16 MHz AVR (sim/cycles.c), exact under simavr; "cycles NAME N" lines.
CYCLES_ELF := $(BUILD)/cycles.elf
cycles: $(CYCLES_ELF)
	@simavr -m $(MCU) -f 16000000 $(CYCLES_ELF) 2>&1 | sed 's/\x1b\[[0-9;]*m//g' \
	  | grep -E '^(cycles|channels|raw|wire_len|set_duty)'

$(CYCLES_ELF): sim/cycles.c src/bsp_protocol.c src/safety.c $(HDR) $(STAMP) | $(BUILD)
	$(CC) $(CFLAGS) sim/cycles.c src/bsp_protocol.c src/safety.c $(LDFLAGS) -o $@

clean:
	rm -rf $(BUILD)
