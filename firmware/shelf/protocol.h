/* The shelf wire protocol, version 1 (services/shelf/PROTOCOL.md): frame encoder, CRC and receiver.
 *
 * Plain C99 with no hardware in it, so the same file builds for the board and for the host test
 * (tests/test_firmware.py), which checks it byte for byte against services/shelf/protocol.py.
 */
#ifndef SHELF_PROTOCOL_H
#define SHELF_PROTOCOL_H

#include <stddef.h>
#include <stdint.h>

#define SHELF_SYNC0 0xAAu
#define SHELF_SYNC1 0x55u
#define SHELF_VERSION 1u
#define SHELF_HEADER_LEN 11u     /* sync 2, version 1, type 1, seq 2, time_us 4, n 1 */
#define SHELF_CRC_LEN 2u
#define SHELF_MAX_VALUES 20u
#define SHELF_FRAME_LEN(n) (SHELF_HEADER_LEN + 2u * (n) + SHELF_CRC_LEN)
#define SHELF_MAX_FRAME SHELF_FRAME_LEN(SHELF_MAX_VALUES) /* 53 */
#define SHELF_COUNT_MAX 4095u    /* 12-bit A/D full scale */

enum shelf_type {
    SHELF_SAMPLES = 0x01,        /* board -> host: one A/D count per channel */
    SHELF_ACK = 0x02,            /* board -> host: [command type, 0 ok / 1 refused] */
    SHELF_VERSION_INFO = 0x03,   /* board -> host, PROTOCOL.md's VERSION: [protocol, channels, max Hz, text..] */
    SHELF_START = 0x81,          /* host -> board */
    SHELF_STOP = 0x82,
    SHELF_SET_RATE = 0x83,       /* values[0] = Hz, 1..1000 */
    SHELF_GET_VERSION = 0x84,    /* no values; answered by VERSION (no ACK) */
};

/* VERSION's values: 3 numbers, then the text "<name> <version>" two bytes a value, first byte low. */
#define SHELF_VERSION_FIXED 3u
#define SHELF_VERSION_TEXT_MAX (2u * (SHELF_MAX_VALUES - SHELF_VERSION_FIXED)) /* 34 bytes */

struct shelf_frame {
    uint8_t type;
    uint16_t seq;
    uint32_t time_us;
    uint8_t n;
    uint16_t values[SHELF_MAX_VALUES];
};

/* CRC-16/CCITT-FALSE: poly 0x1021, init 0xFFFF, no reflection, no final XOR ("123456789" -> 0x29B1). */
uint16_t shelf_crc16(const uint8_t *data, size_t len);

/* Writes one frame into out (room for SHELF_FRAME_LEN(n) bytes); returns its length, 0 if n > 20. */
size_t shelf_encode(uint8_t *out, uint8_t type, uint16_t seq, uint32_t time_us,
                    const uint16_t *values, uint8_t n);

/* Incremental receiver, the board's half of the Python FrameParser: push bytes as they come, then
 * call shelf_rx_next until it returns 0. A rejected candidate (n > 20, unknown version or type, bad
 * CRC) loses only its first sync byte, so a frame starting inside it is still found. */
struct shelf_rx {
    uint8_t buf[SHELF_MAX_FRAME];
    uint8_t len;
    uint32_t rejected;           /* candidates dropped, for a debugger's eyes */
};

void shelf_rx_init(struct shelf_rx *rx);
void shelf_rx_push(struct shelf_rx *rx, uint8_t byte);
int shelf_rx_next(struct shelf_rx *rx, struct shelf_frame *out);

#endif
