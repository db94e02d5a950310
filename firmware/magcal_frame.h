/*
 * magcal_frame.h: encode one v1 frame of the magcal wire protocol (docs/SPEC.md §9).
 *
 * C99, header-only, no allocation, no floating point, no dependencies beyond <stdint.h> and
 * <stddef.h>: drop it into any firmware (Arduino, STM32 HAL, Zephyr, bare metal).
 *
 * Frame layout, little-endian:
 *   offset 0      2 bytes   sync 0xA5 0x5A
 *   offset 2      1 byte    protocol version, 1
 *   offset 3      1 byte    number of sensors n (1..255)
 *   offset 4      4 bytes   sequence number, +1 per frame, wraps
 *   offset 8      4 bytes   device time in microseconds, wraps
 *   offset 12     6n bytes  3n x u16 ADC counts: sensor 1 x, y, z, sensor 2 x, y, z, ...
 *   offset 12+6n  2 bytes   CRC-16/CCITT-FALSE (poly 0x1021, init 0xFFFF, no reflection,
 *                           xorout 0) over bytes 2 .. 12+6n-1, stored little-endian
 *
 * A 32-sensor frame is MAGCAL_FRAME_LEN(32) = 206 bytes.
 *
 *   uint8_t buf[MAGCAL_FRAME_LEN(32)];
 *   size_t len = magcal_encode_frame(buf, sizeof buf, seq++, micros(), counts, 32);
 *   if (len) Serial.write(buf, len);
 */
#ifndef MAGCAL_FRAME_H
#define MAGCAL_FRAME_H

#include <stddef.h>
#include <stdint.h>

#define MAGCAL_FRAME_SYNC0 0xA5u
#define MAGCAL_FRAME_SYNC1 0x5Au
#define MAGCAL_FRAME_VERSION 1u
#define MAGCAL_FRAME_HEADER_LEN 12u
#define MAGCAL_FRAME_CRC_LEN 2u
/* Bytes of a frame carrying n sensors. */
#define MAGCAL_FRAME_LEN(n) (MAGCAL_FRAME_HEADER_LEN + 6u * (size_t)(n) + MAGCAL_FRAME_CRC_LEN)

#ifdef __cplusplus
extern "C" {
#endif

/* CRC-16/CCITT-FALSE, bit by bit: slow but tiny (no table); ~50 us for a 206-byte frame on
 * a 72 MHz Cortex-M4, well inside a 10 ms frame period. Continue from `crc` (0xFFFF to start). */
static inline uint16_t magcal_crc16_update(uint16_t crc, const uint8_t *data, size_t len)
{
    size_t i;
    int bit;
    for (i = 0; i < len; i++) {
        crc ^= (uint16_t)((uint16_t)data[i] << 8);
        for (bit = 0; bit < 8; bit++) {
            crc = (crc & 0x8000u) ? (uint16_t)((crc << 1) ^ 0x1021u) : (uint16_t)(crc << 1);
        }
    }
    return crc;
}

static inline void magcal_put_u16le(uint8_t *p, uint16_t v)
{
    p[0] = (uint8_t)(v & 0xFFu);
    p[1] = (uint8_t)(v >> 8);
}

static inline void magcal_put_u32le(uint8_t *p, uint32_t v)
{
    p[0] = (uint8_t)(v & 0xFFu);
    p[1] = (uint8_t)((v >> 8) & 0xFFu);
    p[2] = (uint8_t)((v >> 16) & 0xFFu);
    p[3] = (uint8_t)(v >> 24);
}

/*
 * Writes one frame into `out` (capacity `cap` bytes): `counts` holds 3 * n_sensors ADC
 * readings, sensor-major (s1 x, s1 y, s1 z, s2 x, ...). Returns the bytes written, or 0 when
 * `cap` is smaller than MAGCAL_FRAME_LEN(n_sensors), n_sensors is 0, or a pointer is NULL.
 */
static inline size_t magcal_encode_frame(uint8_t *out, size_t cap, uint32_t seq, uint32_t t_us,
                                         const uint16_t *counts, uint8_t n_sensors)
{
    size_t len, i, channels;
    uint16_t crc;
    if (out == NULL || counts == NULL || n_sensors == 0) {
        return 0;
    }
    len = MAGCAL_FRAME_LEN(n_sensors);
    if (cap < len) {
        return 0;
    }
    out[0] = MAGCAL_FRAME_SYNC0;
    out[1] = MAGCAL_FRAME_SYNC1;
    out[2] = MAGCAL_FRAME_VERSION;
    out[3] = n_sensors;
    magcal_put_u32le(out + 4, seq);
    magcal_put_u32le(out + 8, t_us);
    channels = 3u * (size_t)n_sensors;
    for (i = 0; i < channels; i++) {
        magcal_put_u16le(out + MAGCAL_FRAME_HEADER_LEN + 2u * i, counts[i]);
    }
    crc = magcal_crc16_update(0xFFFFu, out + 2, len - MAGCAL_FRAME_CRC_LEN - 2u);
    magcal_put_u16le(out + len - MAGCAL_FRAME_CRC_LEN, crc);
    return len;
}

#ifdef __cplusplus
}
#endif

#endif /* MAGCAL_FRAME_H */
