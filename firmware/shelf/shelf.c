/* The board's protocol behaviour (see shelf.h). */
#include "shelf.h"

static uint32_t period_of(uint16_t hz)
{
    return (1000000u + hz / 2u) / hz;   /* rounded, as the emulator's round(1e6 / rate) */
}

void shelf_init(struct shelf *s, shelf_send_fn *send)
{
    s->send = send;
    shelf_rx_init(&s->rx);
    s->streaming = false;               /* idle after power-up until START */
    s->rate_hz = SHELF_DEFAULT_RATE_HZ;
    s->period_us = period_of(s->rate_hz);
    s->next_us = 0;
    s->seq = 0;
    s->sent = s->lost = 0;
}

static void ack(struct shelf *s, uint8_t command, uint8_t result, uint32_t now_us)
{
    uint8_t frame[SHELF_FRAME_LEN(2)];
    const uint16_t v[2] = {command, result};
    /* seq and clock as they stand, as the emulator does; the host reads only the values. */
    s->send(frame, shelf_encode(frame, SHELF_ACK, s->seq, now_us, v, 2));
}

static void version(struct shelf *s, uint32_t now_us)
{
    static const char text[] = SHELF_FW_NAME " " SHELF_FW_VERSION;
    _Static_assert(sizeof text - 1 <= SHELF_VERSION_TEXT_MAX, "SHELF_FW_NAME SHELF_FW_VERSION: 34 bytes at most");
    _Static_assert(SHELF_CHANNELS >= 1 && SHELF_CHANNELS <= SHELF_MAX_VALUES, "SHELF_CHANNELS must be 1..20");
    uint16_t v[SHELF_MAX_VALUES] = {SHELF_VERSION, SHELF_CHANNELS, SHELF_MAX_RATE_HZ};
    uint8_t n = SHELF_VERSION_FIXED;
    for (size_t i = 0; i < sizeof text - 1; i += 2)   /* an odd length's last value has a 0 high byte */
        v[n++] = (uint16_t)((uint8_t)text[i] | ((uint8_t)text[i + 1] << 8));
    uint8_t frame[SHELF_MAX_FRAME];
    /* seq and clock as they stand, as in an ACK. */
    s->send(frame, shelf_encode(frame, SHELF_VERSION_INFO, s->seq, now_us, v, n));
}

static void command(struct shelf *s, const struct shelf_frame *f, uint32_t now_us)
{
    uint8_t result = 0;
    switch (f->type) {
    case SHELF_START:
        if (!s->streaming)
            s->next_us = now_us;        /* the first sample at once, then every period */
        s->streaming = true;
        break;
    case SHELF_STOP:
        s->streaming = false;
        break;
    case SHELF_GET_VERSION:
        version(s, now_us);
        return;                         /* VERSION is the answer: no ACK */
    case SHELF_SET_RATE: {
        uint16_t hz = f->n ? f->values[0] : 0;
        if (hz >= 1 && hz <= SHELF_MAX_RATE_HZ) {
            s->rate_hz = hz;
            s->period_us = period_of(hz);
        } else {
            result = 1;                 /* refused: out of range, the rate stays */
        }
        break;
    }
    default:
        return;                         /* SAMPLES or ACK sent to the board: not a command, no answer */
    }
    ack(s, f->type, result, now_us);
}

void shelf_rx_byte(struct shelf *s, uint8_t byte, uint32_t now_us)
{
    struct shelf_frame f;
    shelf_rx_push(&s->rx, byte);
    while (shelf_rx_next(&s->rx, &f))
        command(s, &f, now_us);
}

bool shelf_due(struct shelf *s, uint32_t now_us)
{
    if (!s->streaming || (int32_t)(now_us - s->next_us) < 0)
        return false;
    s->next_us += s->period_us;
    /* Fell more than a period behind (a debugger halt, a long stall): start the schedule afresh
     * rather than firing a burst of late samples to catch up. */
    if ((int32_t)(now_us - s->next_us) >= 0)
        s->next_us = now_us + s->period_us;
    return true;
}

void shelf_samples(struct shelf *s, uint32_t time_us, const uint16_t *counts, uint8_t n)
{
    uint8_t frame[SHELF_MAX_FRAME];
    size_t len = shelf_encode(frame, SHELF_SAMPLES, s->seq, time_us, counts, n);
    s->seq++;                           /* spent even if the link drops it: the host sees the gap */
    if (len && s->send(frame, len))
        s->sent++;
    else
        s->lost++;
}

void shelf_missed(struct shelf *s)
{
    s->seq++;
    s->lost++;
}
