# Shelf firmware. `make` builds build/nucleo-f446ze/shelf.{elf,bin}; `make qemu` the netduino2 build
# (QEMU); `make host` the host test driver. CHANNELS=3 for the planar shelf (default 20): build/*-3ch/.
CROSS ?= arm-none-eabi-
CC := $(CROSS)gcc
OBJCOPY := $(CROSS)objcopy
SIZE := $(CROSS)size
HOSTCC ?= gcc
CHANNELS ?= 20
BUILD ?= build

# Cortex-M3 code runs unchanged on the F446's M4F (no FPU use): one instruction set for both builds.
ARCH := -mcpu=cortex-m3 -mthumb
CFLAGS := $(ARCH) -std=c11 -Os -g -Wall -Wextra -Werror -Wno-override-init -ffreestanding \
          -ffunction-sections -fdata-sections -DSHELF_CHANNELS=$(CHANNELS)
LDFLAGS := $(ARCH) -nostdlib -T shelf.ld -Wl,--gc-sections -Wl,--no-warn-rwx-segments
SRC := startup.c main.c clock.c adc.c uart.c shelf.c protocol.c
HDR := $(wildcard *.h) shelf.ld

.PHONY: all nucleo qemu host clean
all: nucleo
# A channel count other than 20 gets a folder of its own, so switching never reuses a stale build.
SUFFIX := $(if $(filter-out 20,$(CHANNELS)),-$(CHANNELS)ch)
NUCLEO := $(BUILD)/nucleo-f446ze$(SUFFIX)
QEMU := $(BUILD)/netduino2-qemu$(SUFFIX)
nucleo: $(NUCLEO)/shelf.bin
qemu: $(QEMU)/shelf.elf
host: $(BUILD)/host/shelf_host

$(NUCLEO)/shelf.elf: $(SRC) $(HDR) Makefile
	@mkdir -p $(@D)
	$(CC) $(CFLAGS) $(LDFLAGS) $(SRC) -lgcc -o $@
	$(SIZE) $@

$(QEMU)/shelf.elf: $(SRC) $(HDR) Makefile
	@mkdir -p $(@D)
	$(CC) $(CFLAGS) -DSHELF_QEMU $(LDFLAGS) $(SRC) -lgcc -o $@
	$(SIZE) $@

%.bin: %.elf
	$(OBJCOPY) -O binary $< $@

# The protocol and the board's behaviour, built for this machine (tests/test_firmware.py).
$(BUILD)/host/shelf_host: host/shelf_host.c shelf.c protocol.c shelf.h protocol.h
	@mkdir -p $(@D)
	$(HOSTCC) -std=c11 -O2 -Wall -Wextra -Werror -I. host/shelf_host.c shelf.c protocol.c -o $@

clean:
	rm -rf $(BUILD)
