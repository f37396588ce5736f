# Builds the cablectl sketch (the Uno, or with BOARD=mega the Mega 2560) with plain avr-gcc against the Debian Arduino core (the way
# the Arduino IDE does: core objects in core.a, sketch objects linked against it), and the
# host test harness of the codec and board logic.
#
#   make              AVR build: $(BUILD)/cablectl.elf and .hex, size report and limits
#   make BOARD=mega   the same for the Arduino Mega 2560 (12 channels), default BUILD=build-mega
#   make check-size   fail if flash > 32256 bytes (Optiboot leaves that) or RAM > 2048 bytes;
#                     on the Mega 253952 (the stk500v2 bootloader takes 8 KiB) and 8192
#   make host         $(BUILD)/host/fw_harness (g++, with sanitizers)
#   make sim          $(BUILD)/sim/simrun: the ELF in simavr (needs libsimavr-dev)
#   make flash        avrdude upload to $(PORT)
#   make clean
#
# Override BUILD=<dir> to build elsewhere (the tests do), ARDUINO_AVR=<dir> for another core.

SKETCH      := cablectl
SKETCH_DIR  := arduino/$(SKETCH)
BOARD       ?= uno
ARDUINO_AVR ?= /usr/share/arduino/hardware/arduino/avr
CORE_DIR    := $(ARDUINO_AVR)/cores/arduino
F_CPU       := 16000000L
PORT        ?= /dev/ttyACM0

ifeq ($(BOARD),uno)
BUILD       ?= build
VARIANT_DIR := $(ARDUINO_AVR)/variants/standard
MCU         := atmega328p
BOARD_DEF   := ARDUINO_AVR_UNO
FLASH_MAX   := 32256
RAM_MAX     := 2048
RAM_WARN    := 1536
AVRDUDE     := -p atmega328p -c arduino -b 115200
else ifeq ($(BOARD),mega)
BUILD       ?= build-mega
VARIANT_DIR := $(ARDUINO_AVR)/variants/mega
MCU         := atmega2560
BOARD_DEF   := ARDUINO_AVR_MEGA2560
FLASH_MAX   := 253952
RAM_MAX     := 8192
RAM_WARN    := 6144
AVRDUDE     := -p atmega2560 -c wiring -b 115200 -D
else
$(error BOARD must be uno or mega, not $(BOARD))
endif

BUILD_ID    ?= $(or $(shell git rev-parse --short=8 HEAD 2>/dev/null | sed 's/^/0x/'),0)

AVR_CC      := avr-gcc
AVR_CXX     := avr-g++
AVR_AR      := avr-ar
AVR_OBJCOPY := avr-objcopy
AVR_SIZE    := avr-size
HOST_CXX    ?= g++
SANITIZE    ?= -fsanitize=address,undefined -fno-sanitize-recover=all

AVR_DEFS    := -mmcu=$(MCU) -DF_CPU=$(F_CPU) -DARDUINO=10807 -D$(BOARD_DEF) -DARDUINO_ARCH_AVR
AVR_INC     := -I$(CORE_DIR) -I$(VARIANT_DIR)
AVR_OPT     := -Os -g -ffunction-sections -fdata-sections -MMD
AVR_CXXSTD  := -std=gnu++11 -fno-exceptions -fno-threadsafe-statics
# gcc-avr 5.4's float.h lacks DECIMAL_DIG, which the core's WString.cpp uses.
# -ffixed-r2 everywhere: R2 is kept for the reset flags a bootloader hands over (hal_avr.cpp).
# -fno-jump-tables (sketch): a switch becomes compares, not an LPM table jump, which simavr
# serves slowly (every LPM walks its I/O modules); on the chip it costs a few bytes.
CORE_FLAGS  := $(AVR_DEFS) $(AVR_INC) $(AVR_OPT) -ffixed-r2 -w -DDECIMAL_DIG=__DECIMAL_DIG__
SKETCH_FLAGS := $(AVR_DEFS) $(AVR_INC) -I$(SKETCH_DIR) $(AVR_OPT) -ffixed-r2 -fno-jump-tables -Wall -Wextra \
                -DCABLECTL_BUILD_ID=$(BUILD_ID)UL

CORE_SRC    := $(wildcard $(CORE_DIR)/*.c $(CORE_DIR)/*.cpp $(CORE_DIR)/*.S)
CORE_OBJ    := $(addprefix $(BUILD)/core/,$(addsuffix .o,$(notdir $(CORE_SRC))))
SKETCH_CPP  := $(wildcard $(SKETCH_DIR)/*.cpp)
SKETCH_HDR  := $(wildcard $(SKETCH_DIR)/*.h)
SKETCH_OBJ  := $(BUILD)/sketch/$(SKETCH).ino.cpp.o \
               $(addprefix $(BUILD)/sketch/,$(addsuffix .o,$(notdir $(SKETCH_CPP))))

ELF := $(BUILD)/$(SKETCH).elf
HEX := $(BUILD)/$(SKETCH).hex
HARNESS := $(BUILD)/host/fw_harness

.PHONY: all size check-size host sim flash clean
.DELETE_ON_ERROR:

all: $(HEX) check-size

$(BUILD)/core/%.c.o: $(CORE_DIR)/%.c
	@mkdir -p $(@D)
	$(AVR_CC) -c -std=gnu11 $(CORE_FLAGS) $< -o $@

$(BUILD)/core/%.cpp.o: $(CORE_DIR)/%.cpp
	@mkdir -p $(@D)
	$(AVR_CXX) -c $(AVR_CXXSTD) $(CORE_FLAGS) $< -o $@

$(BUILD)/core/%.S.o: $(CORE_DIR)/%.S
	@mkdir -p $(@D)
	$(AVR_CC) -c -x assembler-with-cpp $(CORE_FLAGS) $< -o $@

$(BUILD)/core.a: $(CORE_OBJ)
	@rm -f $@
	$(AVR_AR) rcs $@ $^

# Like the IDE: the .ino becomes a .cpp that includes Arduino.h first.
$(BUILD)/sketch/$(SKETCH).ino.cpp: $(SKETCH_DIR)/$(SKETCH).ino
	@mkdir -p $(@D)
	{ printf '#include <Arduino.h>\n#line 1 "%s"\n' "$(abspath $<)"; cat $<; } > $@

$(BUILD)/sketch/$(SKETCH).ino.cpp.o: $(BUILD)/sketch/$(SKETCH).ino.cpp $(SKETCH_HDR)
	$(AVR_CXX) -c $(AVR_CXXSTD) $(SKETCH_FLAGS) $< -o $@

$(BUILD)/sketch/%.cpp.o: $(SKETCH_DIR)/%.cpp $(SKETCH_HDR)
	@mkdir -p $(@D)
	$(AVR_CXX) -c $(AVR_CXXSTD) $(SKETCH_FLAGS) $< -o $@

$(ELF): $(SKETCH_OBJ) $(BUILD)/core.a
	$(AVR_CC) -mmcu=$(MCU) -Os -Wl,--gc-sections -Wl,-Map,$(BUILD)/$(SKETCH).map \
	    -o $@ $(SKETCH_OBJ) $(BUILD)/core.a -lm

$(HEX): $(ELF)
	$(AVR_OBJCOPY) -O ihex -R .eeprom $< $@

size: $(ELF)
	$(AVR_SIZE) $<

# avr-size (Berkeley): text data bss. Flash holds text + data (the .data initialisers), RAM
# holds data + bss; the stack grows down into what is left of the 2048 (Mega: 8192) bytes.
check-size: $(ELF)
	@$(AVR_SIZE) $(ELF)
	@$(AVR_SIZE) $(ELF) | awk -v fmax=$(FLASH_MAX) -v rmax=$(RAM_MAX) -v rwarn=$(RAM_WARN) \
	  'NR == 2 { flash = $$1 + $$2; ram = $$2 + $$3; \
	    printf "flash: %d of %d bytes (%.1f%%)\n", flash, fmax, 100 * flash / fmax; \
	    printf "ram: %d of %d bytes (%.1f%%), %d left for the stack\n", ram, rmax, 100 * ram / rmax, rmax - ram; \
	    bad = 0; \
	    if (flash > fmax) { print "FAIL: flash exceeds the board limit"; bad = 1 } \
	    if (ram > rmax) { print "FAIL: RAM exceeds the board limit"; bad = 1 } \
	    else if (ram > rwarn) print "WARNING: static RAM above " rwarn " bytes leaves little stack"; \
	    exit bad }'

# Host harness: the same codec and board logic, with fake hardware (firmware/host/).
host: $(HARNESS)

HOST_SRC := $(SKETCH_DIR)/proto.cpp $(SKETCH_DIR)/board.cpp $(SKETCH_DIR)/pwm_seq.cpp

$(HARNESS): host/harness.cpp $(HOST_SRC) $(SKETCH_HDR)
	@mkdir -p $(@D)
	$(HOST_CXX) -std=c++11 -O1 -g -Wall -Wextra $(SANITIZE) -I$(SKETCH_DIR) \
	    host/harness.cpp $(HOST_SRC) -o $@

# simavr runner for the real ELF (firmware/sim/simrun.c).
SIMRUN := $(BUILD)/sim/simrun
SIMAVR_INC ?= /usr/include/simavr
sim: $(SIMRUN) $(ELF)

$(SIMRUN): sim/simrun.c
	@mkdir -p $(@D)
	$(CC) -std=gnu11 -O2 -Wall -Wextra -I$(SIMAVR_INC) $< -o $@ -lsimavr -lm

flash: $(HEX)
	avrdude $(AVRDUDE) -P $(PORT) -U flash:w:$(HEX):i

clean:
	rm -rf $(BUILD)

-include $(wildcard $(BUILD)/core/*.d $(BUILD)/sketch/*.d)
