/*
 * cathnav reference firmware: rig link protocol version 1
 * (shared/spec/rig-protocol.md; the emulator in src/rig/emulator.rs is the
 * same rules in Rust, and the two must stay in step).
 *
 * Board: ATmega328P at 16 MHz (Arduino Uno / Nano), USB serial 115200 8N1.
 * Plain avr-libc, no Arduino core: build with `make -C firmware`
 * (Debian: apt-get install gcc-avr avr-libc; flash: make -C firmware flash,
 * which needs avrdude).
 *
 * Pins (TB6600 inputs wired common-cathode: PUL-, DIR-, ENA- to GND):
 *   translation  STEP D2 (PD2)  DIR D5 (PD5)  limit D9  (PB1)
 *   rotation     STEP D3 (PD3)  DIR D6 (PD6)  limit D10 (PB2)
 *   knob         STEP D4 (PD4)  DIR D7 (PD7)  limit D11 (PB3)
 *   ENA+ of all three drivers: D8 (PB0), high = enabled
 * Limit switches are normally closed to GND, so a broken wire reads as
 * "hit" (fail safe). They sit at the low end of each axis (homing: -).
 */

#include <stdint.h>
#include <string.h>

#ifdef HOST
/* Built for the host by host_test.c, which supplies the hardware. */
static void hw_tx(uint8_t c);
static uint8_t hw_switch(uint8_t i);
static void hw_enable(uint8_t on);
static void hw_step_pins(uint8_t dir_set, uint8_t dir_clear, uint8_t pulse);
static volatile uint32_t millis_now;
#define CRITICAL(x) do { x; } while (0)
#else
#include <avr/interrupt.h>
#include <avr/io.h>
#include <util/atomic.h>
#define CRITICAL(x) ATOMIC_BLOCK(ATOMIC_RESTORESTATE) { x; }
#endif

#define F_STEP 20000L /* step interrupt rate, Hz: top speed 20000 steps/s */
#define WATCHDOG_MS 100
#define STATUS_MS 10
#define LINK_MAX_DROPS 3
#define LINK_WINDOW_MS 1000
#define FULL_SCALE 32767L

enum { ST_DISARMED = 0, ST_ARMED = 1, ST_FAULT = 2 };
enum { F_NONE = 0, F_WATCHDOG = 1, F_LINK = 2, F_LIMIT = 3, F_STOP = 4, F_RESET = 5 };

struct axis_cfg {
    uint16_t max_speed, accel;
    int32_t min_pos, max_pos;
};

static struct axis_cfg cfg[3] = {
    {2000, 8000, -100000, 100000}, {2000, 8000, -100000, 100000}, {2000, 8000, -100000, 100000}};

/* Shared with the step interrupt. */
static volatile int32_t position[3];
static volatile int16_t step_rate[3]; /* steps/s, signed; |v| <= F_STEP */
#ifndef HOST
static volatile uint32_t millis_now;
#endif

static int32_t velocity_milli[3]; /* steps/s * 1000, ramped in the 1 ms loop */
static int32_t setpoint[3];       /* -32767..32767 */
static uint8_t state = ST_FAULT, fault = F_RESET;
static uint8_t homing_mask, homed_mask;
static uint8_t window_valid;
static uint16_t last_seq, echo_seq, tx_seq;
static uint32_t fed_at, last_status;
static uint32_t drops[LINK_MAX_DROPS + 1];
static uint8_t drop_head;
static uint8_t status_now = 1;

/* ---- hardware ---- */

#ifndef HOST
static void hw_tx(uint8_t c) {
    while (!(UCSR0A & _BV(UDRE0))) {}
    UDR0 = c;
}
static uint8_t hw_switch(uint8_t i) { return (PINB & _BV(PB1 + i)) != 0; }
static void hw_enable(uint8_t on) { if (on) PORTB |= _BV(PB0); else PORTB &= (uint8_t)~_BV(PB0); }
static void hw_step_pins(uint8_t dir_set, uint8_t dir_clear, uint8_t pulse) {
    PORTD = (uint8_t)((PORTD | dir_set) & ~dir_clear);
    PORTD |= pulse;
    /* TB6600 needs >= 2.2 us high. */
    for (volatile uint8_t d = 0; d < 8; d++) {}
    PORTD &= (uint8_t)~pulse;
}
#endif

/* ---- time and steps ---- */

static uint32_t millis(void) {
    uint32_t m;
    CRITICAL(m = millis_now);
    return m;
}

/* One step-interrupt tick (F_STEP per second): a pulse per axis when its
 * accumulator overflows. */
static void step_tick(void) {
    static uint16_t acc[3];
    static const uint8_t step_bit[3] = {1 << 2, 1 << 3, 1 << 4};
    static const uint8_t dir_bit[3] = {1 << 5, 1 << 6, 1 << 7};
    uint8_t pulse = 0, dir_set = 0, dir_clear = 0;
    for (uint8_t i = 0; i < 3; i++) {
        int16_t v = step_rate[i];
        if (v == 0) continue;
        if (v > 0) dir_set |= dir_bit[i]; else dir_clear |= dir_bit[i];
        acc[i] += (uint16_t)(v > 0 ? v : -v);
        if (acc[i] >= F_STEP) {
            acc[i] -= F_STEP;
            pulse |= step_bit[i];
            position[i] += v > 0 ? 1 : -1;
        }
    }
    hw_step_pins(dir_set, dir_clear, pulse);
}

#ifndef HOST
ISR(TIMER0_COMPA_vect) { millis_now++; }
ISR(TIMER1_COMPA_vect) { step_tick(); }
#endif

static uint8_t switch_closed(uint8_t i) { return hw_switch(i); }

/* ---- serial ---- */

static volatile uint8_t rx_buf[128];
static volatile uint8_t rx_head, rx_tail;

static void rx_put(uint8_t c) {
    uint8_t n = (uint8_t)((rx_head + 1) & 127);
    if (n != rx_tail) { rx_buf[rx_head] = c; rx_head = n; }
}

#ifndef HOST
ISR(USART_RX_vect) { rx_put(UDR0); }
#endif

static int rx_get(void) {
    int c = -1;
    CRITICAL(if (rx_tail != rx_head) { c = rx_buf[rx_tail]; rx_tail = (uint8_t)((rx_tail + 1) & 127); });
    return c;
}

static void tx(uint8_t c) { hw_tx(c); }

/* ---- frames ---- */

static uint32_t crc32c(const uint8_t *p, uint8_t n) {
    uint32_t crc = 0xFFFFFFFFUL;
    while (n--) {
        crc ^= *p++;
        for (uint8_t k = 0; k < 8; k++) crc = (crc >> 1) ^ (0x82F63B78UL & (0UL - (crc & 1)));
    }
    return ~crc;
}

static void put16(uint8_t *b, uint16_t v) { b[0] = (uint8_t)v; b[1] = (uint8_t)(v >> 8); }
static void put32(uint8_t *b, uint32_t v) { for (uint8_t i = 0; i < 4; i++) b[i] = (uint8_t)(v >> (8 * i)); }
static uint16_t get16(const uint8_t *b) { return (uint16_t)b[0] | ((uint16_t)b[1] << 8); }
static uint32_t get32(const uint8_t *b) {
    return (uint32_t)b[0] | ((uint32_t)b[1] << 8) | ((uint32_t)b[2] << 16) | ((uint32_t)b[3] << 24);
}

static void send_frame(uint8_t type, const uint8_t *payload, uint8_t n) {
    uint8_t raw[48];
    raw[0] = 1;
    put16(raw + 1, tx_seq++);
    raw[3] = type;
    memcpy(raw + 4, payload, n);
    put32(raw + 4 + n, crc32c(raw, (uint8_t)(4 + n)));
    uint8_t len = (uint8_t)(8 + n);
    /* COBS: frames are shorter than 254 bytes, so one pass suffices. */
    uint8_t start = 0;
    for (uint8_t i = 0; i <= len; i++) {
        if (i == len || raw[i] == 0) {
            tx((uint8_t)(i - start + 1));
            for (uint8_t j = start; j < i; j++) tx(raw[j]);
            start = (uint8_t)(i + 1);
        }
    }
    tx(0);
}

static uint8_t positions_valid(void) { return homed_mask == 7; }

static void send_status(void) {
    uint8_t p[23];
    put16(p, echo_seq);
    p[2] = state;
    p[3] = fault;
    for (uint8_t i = 0; i < 3; i++) {
        int32_t pos;
        CRITICAL(pos = position[i]);
        put32(p + 4 + 4 * i, (uint32_t)pos);
        int32_t top = cfg[i].max_speed ? cfg[i].max_speed : 1;
        int32_t v = (velocity_milli[i] / 1000) * FULL_SCALE / top;
        if (v > FULL_SCALE) v = FULL_SCALE;
        if (v < -FULL_SCALE) v = -FULL_SCALE;
        put16(p + 16 + 2 * i, (uint16_t)(int16_t)v);
    }
    uint8_t flags = 0;
    for (uint8_t i = 0; i < 3; i++) if (switch_closed(i)) flags |= (uint8_t)(1 << i);
    if (positions_valid()) flags |= 8;
    p[22] = flags;
    send_frame(0x81, p, sizeof p);
    last_status = millis();
    status_now = 0;
}

static void trip(uint8_t f) {
    state = ST_FAULT;
    fault = f;
    homing_mask = 0;
    for (uint8_t i = 0; i < 3; i++) setpoint[i] = 0;
    if (f == F_WATCHDOG || f == F_LIMIT || f == F_RESET) homed_mask = 0;
    status_now = 1;
}

static void dropped(void) {
    uint32_t now = millis();
    drops[drop_head] = now;
    drop_head = (uint8_t)((drop_head + 1) % (LINK_MAX_DROPS + 1));
    /* drops[drop_head] is now the oldest of the last four. */
    uint32_t oldest = drops[drop_head];
    if (oldest != 0 && now - oldest <= LINK_WINDOW_MS && fault != F_LINK) trip(F_LINK);
}

static void handle(const uint8_t *b, uint8_t n) {
    if (n < 8 || crc32c(b, (uint8_t)(n - 4)) != get32(b + n - 4) || b[0] != 1) { dropped(); return; }
    uint8_t type = b[3];
    uint8_t plen = (uint8_t)(n - 8);
    const uint8_t *p = b + 4;
    static const uint8_t want[7] = {0xFF, 0, 6, 0, 1, 36, 0};
    if (type < 1 || type > 6 || want[type] != plen) { dropped(); return; }
    if (type == 0x02)
        for (uint8_t i = 0; i < 3; i++) if ((int16_t)get16(p + 2 * i) == -32768) { dropped(); return; }
    if (type == 0x04 && p[0] > 7) { dropped(); return; }
    if (type == 0x05)
        for (uint8_t i = 0; i < 3; i++)
            if ((int32_t)get32(p + 12 * i + 4) > (int32_t)get32(p + 12 * i + 8)) { dropped(); return; }
    uint16_t seq = get16(b + 1);
    /* A PING while not armed starts a new history (a restarted console). */
    if (type == 0x06 && state != ST_ARMED) window_valid = 0;
    uint16_t d = (uint16_t)(seq - last_seq);
    if (window_valid && (d == 0 || d > 32767)) { dropped(); return; }
    window_valid = 1;
    last_seq = seq;
    echo_seq = seq;
    switch (type) {
    case 0x01: /* ARM */
        fault = F_NONE;
        state = ST_ARMED;
        for (uint8_t i = 0; i < 3; i++) setpoint[i] = 0;
        fed_at = millis();
        memset(drops, 0, sizeof drops);
        hw_enable(1);
        break;
    case 0x02: /* MOTION */
        if (state == ST_ARMED) {
            for (uint8_t i = 0; i < 3; i++) setpoint[i] = (int16_t)get16(p + 2 * i);
            fed_at = millis();
        }
        status_now = 1;
        break;
    case 0x03: trip(F_STOP); break;
    case 0x04:
        if (state == ST_ARMED) { homing_mask |= p[0]; homed_mask &= (uint8_t)~p[0]; }
        break;
    case 0x05:
        if (state != ST_ARMED)
            for (uint8_t i = 0; i < 3; i++) {
                cfg[i].max_speed = get16(p + 12 * i);
                cfg[i].accel = get16(p + 12 * i + 2);
                cfg[i].min_pos = (int32_t)get32(p + 12 * i + 4);
                cfg[i].max_pos = (int32_t)get32(p + 12 * i + 8);
            }
        break;
    case 0x06: status_now = 1; break;
    }
}

/* COBS-decodes one frame in place; its length, or 0 when malformed. */
static uint8_t cobs_decode(uint8_t *b, uint8_t n) {
    uint8_t r = 0, w = 0;
    while (r < n) {
        uint8_t code = b[r++];
        if (code == 0 || r + code - 1 > n) return 0;
        for (uint8_t k = 1; k < code; k++) b[w++] = b[r++];
        if (code != 0xFF && r < n) b[w++] = 0;
    }
    return w;
}

static void step_motors(void) {
    uint8_t moving = state == ST_ARMED, hit = 0;
    for (uint8_t i = 0; i < 3; i++) {
        int32_t top = cfg[i].max_speed;
        int32_t target;
        if (!moving) target = 0;
        else if (homing_mask & (1 << i)) target = -top / 2;
        else target = setpoint[i] * top / FULL_SCALE;
        target *= 1000;
        int32_t dv = (int32_t)cfg[i].accel; /* steps/s^2 * 1 ms * 1000 */
        if (dv == 0) velocity_milli[i] = target;
        else if (velocity_milli[i] < target) velocity_milli[i] = velocity_milli[i] + dv > target ? target : velocity_milli[i] + dv;
        else if (velocity_milli[i] > target) velocity_milli[i] = velocity_milli[i] - dv < target ? target : velocity_milli[i] - dv;
        int32_t pos;
        CRITICAL(pos = position[i]);
        if (switch_closed(i) && velocity_milli[i] < 0) {
            velocity_milli[i] = 0;
            if (homing_mask & (1 << i)) {
                homing_mask &= (uint8_t)~(1 << i);
                homed_mask |= (uint8_t)(1 << i);
                CRITICAL(position[i] = cfg[i].min_pos);
            } else if (moving) hit = 1;
        }
        if (moving && positions_valid() && !(homing_mask & (1 << i)) &&
            ((pos >= cfg[i].max_pos && velocity_milli[i] > 0) || (pos <= cfg[i].min_pos && velocity_milli[i] < 0))) {
            velocity_milli[i] = 0; /* the axis that hits its soft limit stops on it */
            hit = 1;
        }
        int32_t v = velocity_milli[i] / 1000;
        if (v > F_STEP - 1) v = F_STEP - 1;
        if (v < -(F_STEP - 1)) v = -(F_STEP - 1);
        CRITICAL(step_rate[i] = (int16_t)v);
    }
    if (hit) trip(F_LIMIT);
    if (state != ST_ARMED && !velocity_milli[0] && !velocity_milli[1] && !velocity_milli[2]) hw_enable(0);
}

/* One pass of the main loop: frames in, the 1 ms motion update, STATUS. */
static uint8_t frame[64];
static uint8_t frame_n, frame_overlong;
static uint32_t last_ms;

static void poll_once(void) {
    int c;
    while ((c = rx_get()) >= 0) {
        if (c == 0) {
            if (frame_overlong) dropped();
            else if (frame_n) { uint8_t len = cobs_decode(frame, frame_n); if (len) handle(frame, len); else dropped(); }
            frame_n = 0; frame_overlong = 0;
        } else if (frame_n >= sizeof frame) frame_overlong = 1;
        else frame[frame_n++] = (uint8_t)c;
    }
    uint32_t now = millis();
    if (now != last_ms) {
        last_ms = now;
        if (state == ST_ARMED && now - fed_at >= WATCHDOG_MS) trip(F_WATCHDOG);
        step_motors();
    }
    if (status_now || now - last_status >= STATUS_MS) send_status();
}

#ifndef HOST
int main(void) {
    DDRD |= 0xFC;              /* D2..D7 outputs */
    DDRB |= _BV(PB0);          /* enable */
    PORTB |= _BV(PB1) | _BV(PB2) | _BV(PB3); /* pull-ups on the switches */
    UCSR0A = _BV(U2X0);
    UBRR0 = 16;                /* 115200 at 16 MHz with U2X */
    UCSR0B = _BV(RXEN0) | _BV(TXEN0) | _BV(RXCIE0);
    UCSR0C = _BV(UCSZ01) | _BV(UCSZ00);
    TCCR0A = _BV(WGM01); TCCR0B = _BV(CS01) | _BV(CS00); OCR0A = 249; TIMSK0 = _BV(OCIE0A); /* 1 kHz */
    TCCR1B = _BV(WGM12) | _BV(CS10); OCR1A = (uint16_t)(F_CPU / F_STEP - 1); TIMSK1 = _BV(OCIE1A);
    sei();
    last_ms = millis();
    for (;;) poll_once();
}
#endif
