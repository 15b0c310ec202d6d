# The reference firmware for an ATmega328P board (Arduino Uno / Nano).
# Needs: apt-get install gcc-avr avr-libc   (flash: avrdude)
MCU ?= atmega328p
F_CPU ?= 16000000UL
PORT ?= /dev/ttyACM0
PROGRAMMER ?= arduino
CFLAGS = -mmcu=$(MCU) -DF_CPU=$(F_CPU) -Os -std=gnu11 -Wall -Wextra -Werror

build/cathnav-rig.hex: build/cathnav-rig.elf
	avr-objcopy -O ihex -R .eeprom $< $@
	avr-size $<

build/cathnav-rig.elf: cathnav-rig.c
	mkdir -p build
	avr-gcc $(CFLAGS) -o $@ $<

flash: build/cathnav-rig.hex
	avrdude -p $(MCU) -c $(PROGRAMMER) -P $(PORT) -b 115200 -U flash:w:$<:i

clean:
	rm -rf build

.PHONY: flash clean host-test
host-test: host_test.c cathnav-rig.c
	mkdir -p build
	$(HOSTCC) -DHOST -O1 -Wall -Wextra -Werror -o build/fw-host host_test.c

HOSTCC ?= cc
