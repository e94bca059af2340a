/* The board's behaviour on the wire, with no hardware in it (so the host test drives it too):
 * idle after power-up, START/STOP/SET_RATE answered with an ACK, GET_VERSION with VERSION, the sample schedule, the
 * sequence numbers. The emulator's `Board` (emulators/shelf.py) is the model it copies.
 */
#ifndef SHELF_SHELF_H
#define SHELF_SHELF_H

#include <stdbool.h>
#include "protocol.h"

#define SHELF_DEFAULT_RATE_HZ 200u
#define SHELF_MAX_RATE_HZ 1000u

/* What GET_VERSION is answered with: "<name> <version>", at most SHELF_VERSION_TEXT_MAX bytes. */
#define SHELF_FW_NAME "tsc-twin shelf firmware"
#define SHELF_FW_VERSION "1.1.0"    /* the first with GET_VERSION; bump on every change a host could see */
#ifndef SHELF_CHANNELS
#define SHELF_CHANNELS 20           /* as board.h; the Makefile's CHANNELS=N sets both */
#endif

/* Hands a finished frame to the link; false if it had no room (the frame is then lost, and the
 * host sees the gap in the sequence numbers). */
typedef bool shelf_send_fn(const uint8_t *frame, size_t len);

struct shelf {
    shelf_send_fn *send;
    struct shelf_rx rx;
    bool streaming;
    uint16_t rate_hz;
    uint32_t period_us;
    uint32_t next_us;        /* device time the next sample is due */
    uint16_t seq;            /* of the next SAMPLES frame */
    uint32_t sent, lost;     /* SAMPLES frames handed over / refused by the link */
};

void shelf_init(struct shelf *s, shelf_send_fn *send);

/* One received byte; a completed command is acted on and answered at once. */
void shelf_rx_byte(struct shelf *s, uint8_t byte, uint32_t now_us);

/* Whether a sample is due at now_us (then the schedule advances by one period). */
bool shelf_due(struct shelf *s, uint32_t now_us);

/* A finished scan taken at time_us: one SAMPLES frame, and the next sequence number. */
void shelf_samples(struct shelf *s, uint32_t time_us, const uint16_t *counts, uint8_t n);

/* A sample that was due but could not be taken (the A/D was still busy): its sequence number is
 * spent, so the host counts it as a gap instead of never knowing. */
void shelf_missed(struct shelf *s);

#endif
