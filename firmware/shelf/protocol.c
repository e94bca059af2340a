/* Frame encoder, CRC and receiver of the shelf protocol (see protocol.h). */
#include "protocol.h"

uint16_t shelf_crc16(const uint8_t *data, size_t len)
{
    /* Bitwise rather than a 512-byte table: a 53-byte frame costs ~2k cycles, 2 % of the CPU at 1 kHz. */
    uint16_t crc = 0xFFFFu;
    while (len--) {
        crc ^= (uint16_t)(*data++) << 8;
        for (int bit = 0; bit < 8; bit++)
            crc = (crc & 0x8000u) ? (uint16_t)((crc << 1) ^ 0x1021u) : (uint16_t)(crc << 1);
    }
    return crc;
}

static void put16le(uint8_t *p, uint16_t v)
{
    p[0] = (uint8_t)v;
    p[1] = (uint8_t)(v >> 8);
}

static uint16_t get16le(const uint8_t *p)
{
    return (uint16_t)(p[0] | (p[1] << 8));
}

size_t shelf_encode(uint8_t *out, uint8_t type, uint16_t seq, uint32_t time_us,
                    const uint16_t *values, uint8_t n)
{
    if (n > SHELF_MAX_VALUES)
        return 0;
    out[0] = SHELF_SYNC0;
    out[1] = SHELF_SYNC1;
    out[2] = SHELF_VERSION;
    out[3] = type;
    put16le(out + 4, seq);
    put16le(out + 6, (uint16_t)time_us);
    put16le(out + 8, (uint16_t)(time_us >> 16));
    out[10] = n;
    for (uint8_t i = 0; i < n; i++)
        put16le(out + SHELF_HEADER_LEN + 2u * i, values[i]);
    size_t body = SHELF_HEADER_LEN + 2u * n;
    /* Over version..values, and big-endian unlike every other field (PROTOCOL.md). */
    uint16_t crc = shelf_crc16(out + 2, body - 2);
    out[body] = (uint8_t)(crc >> 8);
    out[body + 1] = (uint8_t)crc;
    return body + SHELF_CRC_LEN;
}

void shelf_rx_init(struct shelf_rx *rx)
{
    rx->len = 0;
    rx->rejected = 0;
}

static void drop(struct shelf_rx *rx, uint8_t count)
{
    for (uint8_t i = count; i < rx->len; i++)
        rx->buf[i - count] = rx->buf[i];
    rx->len = (uint8_t)(rx->len - count);
}

static int known_type(uint8_t t)
{
    return t == SHELF_SAMPLES || t == SHELF_ACK || t == SHELF_VERSION_INFO || t == SHELF_START || t == SHELF_STOP ||
           t == SHELF_SET_RATE || t == SHELF_GET_VERSION;
}

void shelf_rx_push(struct shelf_rx *rx, uint8_t byte)
{
    /* shelf_rx_next decides as soon as a candidate is complete, so a full buffer here means the
     * caller pushed without draining; dropping the oldest byte keeps the buffer in bounds. */
    if (rx->len == sizeof rx->buf)
        drop(rx, 1);
    rx->buf[rx->len++] = byte;
}

int shelf_rx_next(struct shelf_rx *rx, struct shelf_frame *out)
{
    for (;;) {
        /* Find the sync: anything before it belongs to no frame. */
        uint8_t i = 0;
        while (i < rx->len && !(rx->buf[i] == SHELF_SYNC0 && (i + 1 == rx->len || rx->buf[i + 1] == SHELF_SYNC1)))
            i++;
        drop(rx, i);
        if (rx->len < SHELF_HEADER_LEN)
            return 0;
        uint8_t n = rx->buf[10];
        if (n > SHELF_MAX_VALUES || rx->buf[2] != SHELF_VERSION || !known_type(rx->buf[3])) {
            rx->rejected++;
            drop(rx, 1);     /* only the first sync byte: a frame may start inside this one */
            continue;
        }
        size_t flen = SHELF_FRAME_LEN(n);
        if (rx->len < flen)
            return 0;
        uint16_t crc = (uint16_t)((rx->buf[flen - 2] << 8) | rx->buf[flen - 1]);
        if (crc != shelf_crc16(rx->buf + 2, flen - 4)) {
            rx->rejected++;
            drop(rx, 1);
            continue;
        }
        out->type = rx->buf[3];
        out->seq = get16le(rx->buf + 4);
        out->time_us = (uint32_t)get16le(rx->buf + 6) | ((uint32_t)get16le(rx->buf + 8) << 16);
        out->n = n;
        for (uint8_t k = 0; k < n; k++)
            out->values[k] = get16le(rx->buf + SHELF_HEADER_LEN + 2u * k);
        drop(rx, (uint8_t)flen);
        return 1;
    }
}
