/* The few STM32F2/F4 registers this firmware touches, written out by hand: Debian packages no
 * CMSIS device headers. The layouts are those of RM0390 (F446) and RM0033 (F205/F207), which agree
 * on every register used here; the STM32F4 is register-compatible with the F2 in these blocks.
 */
#ifndef SHELF_STM32_H
#define SHELF_STM32_H

#include <stdint.h>

#define REG volatile uint32_t

typedef struct {
    REG CR, PLLCFGR, CFGR, CIR, AHB1RSTR, AHB2RSTR, AHB3RSTR, _r0, APB1RSTR, APB2RSTR, _r1[2];
    REG AHB1ENR, AHB2ENR, AHB3ENR, _r2, APB1ENR, APB2ENR;
} rcc_t;
#define RCC ((rcc_t *)0x40023800u)
#define RCC_CR_HSEON (1u << 16)
#define RCC_CR_HSERDY (1u << 17)
#define RCC_CR_HSEBYP (1u << 18)
#define RCC_CR_PLLON (1u << 24)
#define RCC_CR_PLLRDY (1u << 25)
#define RCC_PLLCFGR_SRC_HSE (1u << 22)
#define RCC_CFGR_SW_PLL 2u
#define RCC_CFGR_SWS_MASK (3u << 2)
#define RCC_CFGR_SWS_PLL (2u << 2)
#define RCC_AHB1ENR_GPIO(port) (1u << (port))   /* port 0 = A */
#define RCC_AHB1ENR_DMA2 (1u << 22)
#define RCC_APB1ENR_TIM2 (1u << 0)
#define RCC_APB1ENR_USART3 (1u << 18)
#define RCC_APB2ENR_ADC1 (1u << 8)
#define RCC_APB2ENR_ADC3 (1u << 10)

#define FLASH_ACR (*(REG *)0x40023C00u)
#define FLASH_ACR_PRFTEN (1u << 8)
#define FLASH_ACR_ICEN (1u << 9)
#define FLASH_ACR_DCEN (1u << 10)

typedef struct {
    REG MODER, OTYPER, OSPEEDR, PUPDR, IDR, ODR, BSRR, LCKR, AFR[2];
} gpio_t;
#define GPIO(port) ((gpio_t *)(0x40020000u + 0x400u * (port)))
enum { PORT_A, PORT_B, PORT_C, PORT_D, PORT_E, PORT_F };
#define GPIO_MODE_AF 2u
#define GPIO_MODE_ANALOG 3u

typedef struct {
    REG SR, DR, BRR, CR1, CR2, CR3, GTPR;
} usart_t;
#define USART3 ((usart_t *)0x40004800u)
#define USART3_IRQ 39
#define USART_SR_ORE (1u << 3)
#define USART_SR_RXNE (1u << 5)
#define USART_SR_TXE (1u << 7)
#define USART_CR1_RE (1u << 2)
#define USART_CR1_TE (1u << 3)
#define USART_CR1_RXNEIE (1u << 5)
#define USART_CR1_UE (1u << 13)

typedef struct {
    REG CR1, CR2, SMCR, DIER, SR, EGR, CCMR1, CCMR2, CCER, CNT, PSC, ARR;
} tim_t;
#define TIM2 ((tim_t *)0x40000000u)   /* 32 bits wide on the F2 and F4 */
#define TIM_CR1_CEN 1u
#define TIM_EGR_UG 1u

typedef struct {
    REG SR, CR1, CR2, SMPR1, SMPR2, JOFR[4], HTR, LTR, SQR1, SQR2, SQR3, JSQR, JDR[4], DR;
} adc_t;
#define ADC1 ((adc_t *)0x40012000u)
#define ADC3 ((adc_t *)0x40012200u)
#define ADC_CCR (*(REG *)0x40012304u)  /* common to the three ADCs */
#define ADC_CCR_ADCPRE_DIV2 (0u << 16)
#define ADC_SR_OVR (1u << 5)
#define ADC_CR1_SCAN (1u << 8)
#define ADC_CR2_ADON (1u << 0)
#define ADC_CR2_DMA (1u << 8)
#define ADC_CR2_SWSTART (1u << 30)
#define ADC_SMP_84 4u                  /* sample time code: 84 ADC cycles */

typedef struct {
    REG CR, NDTR, PAR, M0AR, M1AR, FCR;
} dma_stream_t;
typedef struct {
    REG LISR, HISR, LIFCR, HIFCR;
    dma_stream_t S[8];
} dma_t;
#define DMA2 ((dma_t *)0x40026400u)
#define DMA_SxCR_EN (1u << 0)
#define DMA_SxCR_MINC (1u << 10)
#define DMA_SxCR_PSIZE_16 (1u << 11)
#define DMA_SxCR_MSIZE_16 (1u << 13)
#define DMA_SxCR_CHSEL(c) ((uint32_t)(c) << 25)
/* LISR/LIFCR: streams 0 and 1 (the two used) have their six flags at bit 0 and bit 6. */
#define DMA_FLAGS(stream) (0x3Du << ((stream) == 0 ? 0 : 6))
#define DMA_TCIF(stream) (1u << ((stream) == 0 ? 5 : 11))
#define DMA_TEIF(stream) (1u << ((stream) == 0 ? 3 : 9))

#define NVIC_ISER ((REG *)0xE000E100u)

#endif
