/* Shelf firmware: potentiometers -> 12-bit counts -> SAMPLES frames (services/shelf/PROTOCOL.md).
 *
 * One loop, no RTOS: take commands, start a scan when the schedule says so, send the scan when it
 * is in, keep the transmitter busy. The timestamp is the device clock when the scan started.
 */
#include "board.h"
#include "shelf.h"

static bool send(const uint8_t *frame, size_t len)
{
    return uart_write(frame, (uint32_t)len);
}

int main(void)
{
    static struct shelf shelf;
    uint16_t counts[SHELF_CHANNELS];
    uint32_t scan_us = 0;
    bool scanning = false;

    clock_init();
    adc_init();
    shelf_init(&shelf, send);
    uart_init();

    for (;;) {
        uint8_t b;
        while (uart_getc(&b))
            shelf_rx_byte(&shelf, b, clock_us());

        uint32_t now = clock_us();
        if (shelf_due(&shelf, now)) {
            if (scanning) {
                shelf_missed(&shelf);   /* the last scan is not in yet (cannot happen at 1 kHz: 64 us) */
            } else {
                scan_us = now;
                adc_start();
                scanning = true;
            }
        }
        if (scanning && !adc_busy()) {
            adc_read(counts);
            scanning = false;
            /* A STOP that came during the scan wins: nothing is sent after its ACK. */
            if (shelf.streaming)
                shelf_samples(&shelf, scan_us, counts, SHELF_CHANNELS);
        }
        uart_pump();
    }
}
