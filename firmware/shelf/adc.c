/* The potentiometers: ADC1 (and ADC3 for channels 16-20) in scan mode, each emptied by DMA2.
 *
 * One scan per sample, started by software when the schedule says so (main.c): each A/D converts
 * its sequence once, its DMA stream moves the results to RAM, and the stream's transfer-complete
 * flag says the scan is in. The streams are armed afresh for every scan (not circular), so an
 * overrun or a missed request can never leave the buffer shifted by a channel.
 */
#include "board.h"

static const struct pot_pin pins[] = {BOARD_POT_PINS};
_Static_assert(SHELF_CHANNELS >= 1 && SHELF_CHANNELS <= (int)(sizeof pins / sizeof pins[0]),
               "SHELF_CHANNELS must be 1..20");

/* Per A/D: its DMA stream and channel (RM0390 table 29: ADC1 on DMA2 stream 0 channel 0, ADC3 on
 * stream 1 channel 2), its sequence length, and where its results land. */
struct scanner {
    adc_t *adc;
    uint8_t stream, dma_channel;
    uint8_t n;
    volatile uint16_t buf[16];
};
static struct scanner scanners[2] = {{ADC1, 0, 0, 0, {0}}, {ADC3, 1, 2, 0, {0}}};

static struct scanner *scanner_of(const adc_t *adc)
{
    return adc == ADC1 ? &scanners[0] : &scanners[1];
}

static void sequence(adc_t *adc, uint8_t rank, uint8_t channel)
{
    /* SQR3 holds ranks 1-6, SQR2 7-12, SQR1 13-16 (5 bits each); SMPR2 channels 0-9, SMPR1 10-18. */
    REG *sqr = rank < 6 ? &adc->SQR3 : rank < 12 ? &adc->SQR2 : &adc->SQR1;
    *sqr |= (uint32_t)channel << (5u * (rank % 6u));
    REG *smpr = channel < 10 ? &adc->SMPR2 : &adc->SMPR1;
    *smpr |= ADC_SMP_84 << (3u * (channel % 10u));
}

void adc_init(void)
{
#ifndef SHELF_QEMU
    RCC->AHB1ENR |= RCC_AHB1ENR_GPIO(PORT_A) | RCC_AHB1ENR_GPIO(PORT_B) | RCC_AHB1ENR_GPIO(PORT_C) |
                    RCC_AHB1ENR_GPIO(PORT_F) | RCC_AHB1ENR_DMA2;
    RCC->APB2ENR |= RCC_APB2ENR_ADC1 | RCC_APB2ENR_ADC3;
    (void)RCC->APB2ENR;
    ADC_CCR = ADC_CCR_ADCPRE_DIV2;                       /* 48 MHz APB2 / 2 = 24 MHz A/D clock */
#endif
    for (int i = 0; i < SHELF_CHANNELS; i++) {
        const struct pot_pin *p = &pins[i];
        struct scanner *sc = scanner_of(p->adc);
#ifndef SHELF_QEMU
        GPIO(p->port)->MODER |= GPIO_MODE_ANALOG << (2u * p->pin);
#endif
        sequence(p->adc, sc->n++, p->channel);
    }
    for (int k = 0; k < 2; k++) {
        struct scanner *sc = &scanners[k];
        if (!sc->n)
            continue;
        /* 12 bits, right-aligned. 84 cycles at 24 MHz (3.5 us) charge the sample capacitor through a
         * wiper of a 10 kOhm pot (2.5 kOhm at worst) with margin; 96 cycles a channel, 64 us a scan. */
        sc->adc->CR1 = ADC_CR1_SCAN;
        sc->adc->SQR1 |= (uint32_t)(sc->n - 1u) << 20;
        sc->adc->CR2 = ADC_CR2_ADON;
    }
    for (volatile int d = 0; d < 1000; d++)             /* tSTAB: a few us after ADON */
        ;
}

#ifndef SHELF_QEMU
static void arm(struct scanner *sc)
{
    dma_stream_t *s = &DMA2->S[sc->stream];
    s->CR = 0;
    while (s->CR & DMA_SxCR_EN)
        ;
    DMA2->LIFCR = DMA_FLAGS(sc->stream);
    s->PAR = (uint32_t)&sc->adc->DR;
    s->M0AR = (uint32_t)sc->buf;
    s->NDTR = sc->n;
    s->CR = DMA_SxCR_CHSEL(sc->dma_channel) | DMA_SxCR_MINC | DMA_SxCR_PSIZE_16 | DMA_SxCR_MSIZE_16;
    s->CR |= DMA_SxCR_EN;
    sc->adc->SR = 0;                                     /* clear a past overrun */
    /* DDS = 0: the A/D requests DMA only up to the last conversion; toggling DMA rearms it. */
    sc->adc->CR2 &= ~ADC_CR2_DMA;
    sc->adc->CR2 |= ADC_CR2_DMA;
}

void adc_start(void)
{
    for (int k = 0; k < 2; k++)
        if (scanners[k].n)
            arm(&scanners[k]);
    for (int k = 0; k < 2; k++)
        if (scanners[k].n)
            scanners[k].adc->CR2 |= ADC_CR2_SWSTART;
}

int adc_busy(void)
{
    uint32_t flags = DMA2->LISR;
    for (int k = 0; k < 2; k++) {
        const struct scanner *sc = &scanners[k];
        /* A transfer error (TEIF) ends the stream too: report the scan done, its values as they are. */
        if (sc->n && !(flags & (DMA_TCIF(sc->stream) | DMA_TEIF(sc->stream))))
            return 1;
    }
    return 0;
}
#else
/* QEMU 7.2's A/D model (hw/adc/stm32f2xx_adc.c) has no scan, no DMA (the SoC has no DMA model) and
 * never sets EOC: a read of DR while ADON and SWSTART are set returns the previous result + 7
 * (a sawtooth modulo 4096 shared by all channels) and clears SWSTART. So convert one channel per
 * read; the values say nothing about any pin, but every path to the wire is the real one. */
void adc_start(void)
{
    for (int k = 0; k < 2; k++) {
        struct scanner *sc = &scanners[k];
        for (uint8_t r = 0; r < sc->n; r++) {
            sc->adc->CR2 |= ADC_CR2_SWSTART;
            sc->buf[r] = (uint16_t)sc->adc->DR;
        }
    }
}

int adc_busy(void)
{
    return 0;
}
#endif

void adc_read(uint16_t *counts)
{
    uint8_t rank[2] = {0, 0};
    for (int i = 0; i < SHELF_CHANNELS; i++) {
        int k = pins[i].adc == ADC1 ? 0 : 1;
        counts[i] = scanners[k].buf[rank[k]++] & 0x0FFFu;
    }
}
