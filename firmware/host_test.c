/*
 * The reference firmware on the host, for tests (tests/firmware_host.rs):
 * the same C file, with the hardware replaced by a script on stdin and the
 * serial output on stdout. Build: cc -DHOST -o fw-host host_test.c
 *
 * Script lines:
 *   T <ms>          run the firmware's clock up to <ms> (1 ms loop, steps)
 *   W <hex>         bytes arrive on the serial line
 *   S <axis> <0|1>  a limit switch opens (0) or closes (1)
 * Output: one line per frame sent, "<ms> <hex of the frame, with its 00>",
 * and "E <ms> <0|1>" when the drivers' enable changes.
 */
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "cathnav-rig.c"

static uint8_t switches[3];
static int enabled = -1;

static void hw_tx(uint8_t c) {
    static int fresh = 1;
    if (fresh) { printf("%lu ", (unsigned long)millis_now); fresh = 0; }
    printf("%02x", c);
    if (c == 0) { printf("\n"); fresh = 1; }
}
static uint8_t hw_switch(uint8_t i) { return switches[i]; }
static void hw_enable(uint8_t on) {
    if (enabled != on) { enabled = on; printf("E %lu %u\n", (unsigned long)millis_now, on); }
}
static void hw_step_pins(uint8_t dir_set, uint8_t dir_clear, uint8_t pulse) { (void)dir_set; (void)dir_clear; (void)pulse; }

int main(void) {
    char line[4096];
    last_ms = millis();
    poll_once();
    while (fgets(line, sizeof line, stdin)) {
        if (line[0] == 'T') {
            unsigned long to = strtoul(line + 2, NULL, 10);
            while (millis_now < to) {
                for (int k = 0; k < F_STEP / 1000; k++) step_tick();
                millis_now++;
                poll_once();
            }
        } else if (line[0] == 'W') {
            for (char *p = line + 2; p[0] && p[1] && p[0] != '\n'; p += 2) {
                char h[3] = {p[0], p[1], 0};
                rx_put((uint8_t)strtoul(h, NULL, 16));
            }
            poll_once();
        } else if (line[0] == 'S') {
            unsigned a = 0, v = 0;
            if (sscanf(line + 2, "%u %u", &a, &v) == 2 && a < 3) switches[a] = (uint8_t)v;
        }
    }
    return 0;
}
