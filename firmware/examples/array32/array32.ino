// A 32-sensor multiplexed array like the paper's, streaming magcal v1 frames at 100 Hz.
//
// 32 HMC1043 three-axis bridges = 96 signals, amplified by AD623s and routed through DG406
// 16:1 multiplexers onto 8 inputs of a 16-bit ADC (12 signals per input). Each frame sets
// the multiplexer address, waits for the analog path to settle, converts the 8 inputs, and
// repeats for the 12 addresses; then it sends one frame of 96 counts.
//
// Adapt the pin numbers, the ADC driver (read_adc16) and the set/reset pulses of the
// HMC1043 (recommended before each baseline) to your board. magcal_frame.h does the framing.

#include "../../magcal_frame.h"

static const uint8_t N_SENSORS = 32;
static const uint8_t N_INPUTS = 8;      // ADC inputs, one per DG406 output
static const uint8_t N_ADDRESSES = 12;  // signals per input
static const uint8_t MUX_ADDR_PINS[4] = {2, 3, 4, 5};  // DG406 A0..A3, shared by all muxes
static const uint8_t MUX_ENABLE_PIN = 6;
static const uint32_t FRAME_PERIOD_US = 10000;  // 100 frames/s
static const uint32_t SETTLE_US = 20;           // DG406 + AD623 settling after a switch

// Which channel (3 * sensor + axis) sits on input `in` at address `addr`: wiring order of
// the harness, sensor-major here. Change it to match yours; the frame is always sensor-major.
static uint8_t channel_at(uint8_t in, uint8_t addr) { return (uint8_t)(in * N_ADDRESSES + addr); }

// Replace with your 16-bit ADC's read (e.g. an AD7689 over SPI, or the MCU's own ADC).
static uint16_t read_adc16(uint8_t input) { return (uint16_t)analogRead(A0 + input) << 4; }

static uint16_t counts[3 * N_SENSORS];
static uint8_t frame[MAGCAL_FRAME_LEN(32)];
static uint32_t seq = 0;
static uint32_t next_frame_us = 0;

void setup() {
  for (uint8_t i = 0; i < 4; i++) pinMode(MUX_ADDR_PINS[i], OUTPUT);
  pinMode(MUX_ENABLE_PIN, OUTPUT);
  digitalWrite(MUX_ENABLE_PIN, HIGH);
  Serial.begin(921600);  // SPEC §9: 921600 baud 8N1
  next_frame_us = micros();
}

void loop() {
  if ((int32_t)(micros() - next_frame_us) < 0) return;
  next_frame_us += FRAME_PERIOD_US;
  const uint32_t t_us = micros();
  for (uint8_t addr = 0; addr < N_ADDRESSES; addr++) {
    for (uint8_t b = 0; b < 4; b++) digitalWrite(MUX_ADDR_PINS[b], (addr >> b) & 1);
    delayMicroseconds(SETTLE_US);
    for (uint8_t in = 0; in < N_INPUTS; in++) counts[channel_at(in, addr)] = read_adc16(in);
  }
  const size_t len = magcal_encode_frame(frame, sizeof frame, seq++, t_us, counts, N_SENSORS);
  if (len) Serial.write(frame, len);
}
