/* Host test driver: the firmware's protocol.c and shelf.c behind a line-oriented script on stdin, so
 * tests/test_firmware.py can hold them against services/shelf/protocol.py. One reply line per
 * request, and one "tx <hex>" line before it for every frame the board would have sent.
 *
 *   crc <hex>                           -> crc <4 hex digits>
 *   frame <type> <seq> <time_us> [v..]  -> frame <hex>          (shelf_encode directly)
 *   rx <now_us> <hex>                   -> ok                   (bytes into the board)
 *   sample <time_us> [v..]              -> ok                   (a finished scan)
 *   due <from_us> <to_us>               -> due <count> <first_us> <last_us>  (1 us steps)
 *   state                               -> state <streaming> <rate_hz> <period_us> <seq> <rejected>
 */
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include "../shelf.h"

static void hex_out(const char *tag, const uint8_t *p, size_t n)
{
    printf("%s ", tag);
    for (size_t i = 0; i < n; i++)
        printf("%02x", p[i]);
    printf("\n");
}

static bool send(const uint8_t *frame, size_t len)
{
    hex_out("tx", frame, len);
    return true;
}

static size_t hex_in(const char *s, uint8_t *out, size_t cap)
{
    size_t n = 0;
    while (s[0] && s[1] && n < cap) {
        unsigned v;
        if (sscanf(s, "%2x", &v) != 1)
            break;
        out[n++] = (uint8_t)v;
        s += 2;
    }
    return n;
}

/* Up to 32 numbers after the keyword (more than a frame holds, so the n > 20 refusal is reachable). */
static int numbers(char *rest, unsigned long *out)
{
    int n = 0;
    for (char *tok = strtok(rest, " \t\n"); tok && n < 32; tok = strtok(NULL, " \t\n"))
        out[n++] = strtoul(tok, NULL, 0);
    return n;
}

int main(void)
{
    static struct shelf board;
    static char line[8192];
    shelf_init(&board, send);
    while (fgets(line, sizeof line, stdin)) {
        char cmd[16] = "";
        int off = 0;
        if (sscanf(line, "%15s %n", cmd, &off) < 1)
            continue;
        char *rest = line + off;
        unsigned long a[32];
        if (!strcmp(cmd, "crc")) {
            static uint8_t data[4096];
            size_t n = hex_in(rest, data, sizeof data);
            printf("crc %04x\n", shelf_crc16(data, n));
        } else if (!strcmp(cmd, "frame")) {
            int k = numbers(rest, a);
            uint16_t v[32];
            uint8_t out[SHELF_MAX_FRAME];
            for (int i = 3; i < k; i++)
                v[i - 3] = (uint16_t)a[i];
            size_t n = shelf_encode(out, (uint8_t)a[0], (uint16_t)a[1], (uint32_t)a[2], v, (uint8_t)(k - 3));
            hex_out("frame", out, n);
        } else if (!strcmp(cmd, "rx")) {
            char *hex = NULL;
            unsigned long now = strtoul(rest, &hex, 0);
            static uint8_t data[4096];
            size_t n = hex_in(hex + strspn(hex, " \t"), data, sizeof data);
            for (size_t i = 0; i < n; i++)
                shelf_rx_byte(&board, data[i], (uint32_t)now);
            printf("ok\n");
        } else if (!strcmp(cmd, "sample")) {
            int k = numbers(rest, a);
            uint16_t v[32];
            for (int i = 1; i < k; i++)
                v[i - 1] = (uint16_t)a[i];
            shelf_samples(&board, (uint32_t)a[0], v, (uint8_t)(k - 1));
            printf("ok\n");
        } else if (!strcmp(cmd, "due")) {
            numbers(rest, a);
            unsigned long count = 0, first = 0, last = 0;
            for (unsigned long t = a[0]; t <= a[1]; t++) {
                if (shelf_due(&board, (uint32_t)t)) {
                    if (!count++)
                        first = t;
                    last = t;
                }
            }
            printf("due %lu %lu %lu\n", count, first, last);
        } else if (!strcmp(cmd, "state")) {
            printf("state %d %u %lu %u %lu\n", board.streaming, board.rate_hz, (unsigned long)board.period_us,
                   board.seq, (unsigned long)board.rx.rejected);
        } else {
            printf("error unknown request %s\n", cmd);
        }
        fflush(stdout);
    }
    return 0;
}
