// teop_robot.ino -- reference firmware for an Arduino Nano (ATmega328P) differential-drive robot
// speaking the teop line protocol, version 1 (firmware/PROTOCOL.md) over USB serial or an
// HC-05 module on the hardware serial pins.
//
// Hardware (change the pin table below to match yours):
//   L298N / TB6612 motor driver: ENA/ENB PWM, IN1..IN4 direction      -> wheels
//   two quadrature-less wheel encoders on interrupt pins 2 and 3     -> odometry (degrees)
//   HC-SR04 ultrasonic ahead (TRIG/ECHO) and one on the left          -> ranges in cm
//   two TCRT5000 IR reflectance sensors on A0 / A7                    -> the line pair
//   TCS3200 colour sensor (S0/S1/S2/S3/OUT) looking down              -> marker colour
//   SG90 servo on pin 10 (Timer1's OC1B, 50 Hz)                       -> the claw
//   battery through a 1:2 divider on A6                               -> millivolts
// Every pin of an Uno is taken by the list above; the Nano's analog-only A6 / A7 carry the
// battery and the right IR sensor, which frees A1 / A2 for the TCS3200's S0 / S1.
// Flash with the Arduino IDE or `arduino-cli compile --fqbn arduino:avr:nano firmware/teop_robot`;
// `make test` compiles it for the ATmega328P with Debian's gcc-avr and arduino-core-avr
// (tests/test_firmware_build.py).

#include <Arduino.h>

#if NUM_ANALOG_INPUTS < 8
#error "this pin table needs the Nano's A6 and A7 (an Uno has no free pin for the TCS3200's S0/S1)"
#endif

static const char FIRMWARE[] = "0.4";
static const char NAME[] = "ardu";
static const char CAPS[] = "WCDLFIO";

// --- pins -----------------------------------------------------------------------------------
const uint8_t PIN_ENA = 5, PIN_IN1 = 7, PIN_IN2 = 8;    // left wheel
const uint8_t PIN_ENB = 6, PIN_IN3 = 9, PIN_IN4 = 11;   // right wheel
const uint8_t PIN_ENC_L = 2, PIN_ENC_R = 3;             // encoder interrupts
const uint8_t PIN_TRIG_F = 12, PIN_ECHO_F = 13;         // ultrasonic ahead
const uint8_t PIN_TRIG_L = 12, PIN_ECHO_L = A4;         // ultrasonic left: one trigger pin, read in turn
const uint8_t PIN_IR_L = A0, PIN_IR_R = A7;             // line pair (A7: analog input only)
const uint8_t PIN_BATT = A6;                            // analog input only
const uint8_t PIN_CS_S0 = A1, PIN_CS_S1 = A2;           // TCS3200 output frequency scaling
const uint8_t PIN_CS_S2 = A5, PIN_CS_S3 = 4, PIN_CS_OUT = A3;     // TCS3200 filter select and output
const uint8_t PIN_CLAW = 10;                            // OC1B: Timer1 makes the servo pulse

const float DEG_PER_TICK = 360.0 / 20.0;   // a 20-slot encoder disc on the wheel shaft
const uint16_t IR_BLACK = 850, IR_WHITE = 120;  // raw ADC on the line and on the floor: calibrate
const uint8_t MAX_LINE = 96;

volatile long ticksL = 0, ticksR = 0;
int8_t dirL = 0, dirR = 0;             // sign of the commanded power: the encoders cannot tell
unsigned long deadmanAt = 0;           // millis() when the wheels stop by themselves (0: off)
char line[MAX_LINE + 1];
uint8_t lineLen = 0;
bool skipping = false;

void onTickL() { ticksL += dirL >= 0 ? 1 : -1; }
void onTickR() { ticksR += dirR >= 0 ? 1 : -1; }

// --- CRC-8, polynomial 0x07 -------------------------------------------------------------------
uint8_t crc8(const char *s, size_t n) {
  uint8_t crc = 0;
  for (size_t i = 0; i < n; i++) {
    crc ^= (uint8_t)s[i];
    for (uint8_t b = 0; b < 8; b++) crc = (crc & 0x80) ? (uint8_t)((crc << 1) ^ 0x07) : (uint8_t)(crc << 1);
  }
  return crc;
}

void sendLine(const char *body) {
  char tail[5];
  snprintf(tail, sizeof tail, "*%02X", crc8(body, strlen(body)));
  Serial.print(body);
  Serial.println(tail);  // println ends in \r\n: the host ignores the \r
}

void reply(uint8_t seq, const char *words) {
  if (seq == 0) return;  // sequence 0: no reply wanted
  char body[MAX_LINE];
  snprintf(body, sizeof body, "=%u %s", seq, words);
  sendLine(body);
}

// --- actuators and sensors ---------------------------------------------------------------------
// The claw servo on Timer1 (no Servo library: the sketch builds with the bare Arduino core):
// fast PWM with TOP = ICR1, prescaler 8 at 16 MHz is 0.5 us a tick, 40000 ticks = 20 ms.
void clawBegin() {
  pinMode(PIN_CLAW, OUTPUT);
  TCCR1A = _BV(COM1B1) | _BV(WGM11);
  TCCR1B = _BV(WGM13) | _BV(WGM12) | _BV(CS11);
  ICR1 = 39999;
}

void clawAngle(uint8_t deg) {  // 0..180 degrees: a 544..2400 us pulse, as the Servo library maps it
  OCR1B = (uint16_t)map(deg, 0, 180, 544, 2400) * 2;
}

void wheel(uint8_t en, uint8_t a, uint8_t b, int pct) {
  digitalWrite(a, pct > 0 ? HIGH : LOW);
  digitalWrite(b, pct < 0 ? HIGH : LOW);
  analogWrite(en, map(abs(pct), 0, 100, 0, 255));
}

void setWheels(int left, int right) {
  dirL = left > 0 ? 1 : left < 0 ? -1 : dirL;
  dirR = right > 0 ? 1 : right < 0 ? -1 : dirR;
  wheel(PIN_ENA, PIN_IN1, PIN_IN2, left);
  wheel(PIN_ENB, PIN_IN3, PIN_IN4, right);
}

int rangeCm(uint8_t trig, uint8_t echo) {
  digitalWrite(trig, LOW);
  delayMicroseconds(2);
  digitalWrite(trig, HIGH);
  delayMicroseconds(10);
  digitalWrite(trig, LOW);
  unsigned long us = pulseIn(echo, HIGH, 15000UL);  // 15 ms: about 2.5 m
  if (us == 0) return 255;
  long cm = us / 58;
  return cm > 255 ? 255 : (int)cm;
}

int reflectPct(uint8_t pin) {  // 0 black .. 100 white
  long raw = analogRead(pin);
  long pct = (long)(IR_BLACK - raw) * 100 / (IR_BLACK - IR_WHITE);
  return pct < 0 ? 0 : pct > 100 ? 100 : (int)pct;
}

unsigned long colourPeriod(bool s2, bool s3) {
  digitalWrite(PIN_CS_S2, s2);
  digitalWrite(PIN_CS_S3, s3);
  return pulseIn(PIN_CS_OUT, LOW, 4000UL);  // shorter period: more of that colour
}

char floorColour() {
  unsigned long r = colourPeriod(LOW, LOW), g = colourPeriod(HIGH, HIGH), b = colourPeriod(LOW, HIGH);
  if (!r || !g || !b) return 'N';
  unsigned long sum = r + g + b;
  if (sum > 2400) return 'K';                        // little light back: black
  if (sum < 450) return 'W';
  if (r < g && r < b) return (g < b * 9 / 10) ? 'Y' : 'R';
  if (g < r && g < b) return 'G';
  return 'B';
}

long batteryMv() { return analogRead(PIN_BATT) * 5000L / 1023L * 2L; }

// --- requests -------------------------------------------------------------------------------
// The version words, ending in millis() since boot: the host tells a reboot (counts from 0
// again) by an uptime less than the last one plus the time since.
void versionWords(char *out, size_t n, const char *head) {
  snprintf(out, n, "%s teop 1 %s %s %s %lu", head, FIRMWARE, NAME, CAPS, millis());
}

void handle(uint8_t seq, char *cmd, char *args) {
  char out[MAX_LINE];
  if (!strcmp(cmd, "V")) {
    versionWords(out, sizeof out, "OK");
    reply(seq, out);
  } else if (!strcmp(cmd, "M")) {
    int l, r;
    long ms;
    if (sscanf(args, "%d %d %ld", &l, &r, &ms) != 3) return reply(seq, "ER args");
    if (l < -100 || l > 100 || r < -100 || r > 100 || ms < 1 || ms > 10000) return reply(seq, "ER range");
    setWheels(l, r);
    deadmanAt = (l || r) ? millis() + (unsigned long)ms : 0;
    if (deadmanAt == 0 && (l || r)) deadmanAt = 1;  // millis() wrapped to exactly 0: still armed
    reply(seq, "OK");
  } else if (!strcmp(cmd, "X")) {
    setWheels(0, 0);
    deadmanAt = 0;
    reply(seq, "OK");
  } else if (!strcmp(cmd, "C")) {
    if (args[0] != '0' && args[0] != '1') return reply(seq, "ER args");
    clawAngle(args[0] == '1' ? 150 : 40);
    delay(300);  // let the servo get there: the reply says the motion is done
    reply(seq, "OK");
  } else if (!strcmp(cmd, "B")) {
    snprintf(out, sizeof out, "OK %ld", batteryMv());
    reply(seq, out);
  } else if (!strcmp(cmd, "S")) {
    noInterrupts();
    long tl = ticksL, tr = ticksR;
    interrupts();
    snprintf(out, sizeof out, "OK %d %d 255 %c %d %d 0 %ld %ld %ld", rangeCm(PIN_TRIG_F, PIN_ECHO_F),
             rangeCm(PIN_TRIG_L, PIN_ECHO_L), floorColour(), reflectPct(PIN_IR_L), reflectPct(PIN_IR_R),
             (long)(tl * DEG_PER_TICK), (long)(tr * DEG_PER_TICK), batteryMv());
    reply(seq, out);
  } else {
    reply(seq, "ER unknown");
  }
}

void onLine(char *s, uint8_t n) {
  if (n < 4 || s[0] != '@') return;
  char *star = strrchr(s, '*');
  if (!star || (s + n) - star != 3) return;
  char cc[3] = {star[1], star[2], 0};
  if ((uint8_t)strtoul(cc, NULL, 16) != crc8(s, star - s)) return;  // garbage: the host retries
  *star = 0;
  char *space = strchr(s, ' ');
  if (!space) return;
  *space = 0;
  uint8_t seq = (uint8_t)atoi(s + 1);
  char *cmd = space + 1;
  char *args = strchr(cmd, ' ');
  if (args) *args++ = 0; else args = cmd + strlen(cmd);
  handle(seq, cmd, args);
}

// --- main loop --------------------------------------------------------------------------------
void setup() {
  Serial.begin(115200);
  pinMode(PIN_IN1, OUTPUT); pinMode(PIN_IN2, OUTPUT); pinMode(PIN_IN3, OUTPUT); pinMode(PIN_IN4, OUTPUT);
  pinMode(PIN_TRIG_F, OUTPUT); pinMode(PIN_ECHO_F, INPUT); pinMode(PIN_ECHO_L, INPUT);
  pinMode(PIN_CS_S0, OUTPUT); pinMode(PIN_CS_S1, OUTPUT);
  pinMode(PIN_CS_S2, OUTPUT); pinMode(PIN_CS_S3, OUTPUT); pinMode(PIN_CS_OUT, INPUT);
  // TCS3200 scaling S0 low, S1 high: 2 % (at most 12 kHz), what the periods in floorColour()
  // assume; left floating the module may sit in power-down (both low) and never answer.
  digitalWrite(PIN_CS_S0, LOW);
  digitalWrite(PIN_CS_S1, HIGH);
  pinMode(PIN_ENC_L, INPUT_PULLUP); pinMode(PIN_ENC_R, INPUT_PULLUP);
  attachInterrupt(digitalPinToInterrupt(PIN_ENC_L), onTickL, RISING);
  attachInterrupt(digitalPinToInterrupt(PIN_ENC_R), onTickR, RISING);
  clawBegin();
  clawAngle(40);
  setWheels(0, 0);
  char hello[MAX_LINE];
  versionWords(hello, sizeof hello, "!HELLO");
  sendLine(hello);  // the host knows we (re)booted
}

void loop() {
  if (deadmanAt && (long)(millis() - deadmanAt) >= 0) {  // no motor command for too long: stop
    setWheels(0, 0);
    deadmanAt = 0;
  }
  while (Serial.available()) {
    char c = (char)Serial.read();
    if (c == '\n') {
      if (!skipping && lineLen) {
        if (line[lineLen - 1] == '\r') lineLen--;
        line[lineLen] = 0;
        onLine(line, lineLen);
      }
      lineLen = 0;
      skipping = false;
    } else if (skipping) {
      continue;
    } else if (c == '\r' && lineLen < MAX_LINE) {
      line[lineLen++] = c;  // kept only as the line's last byte (PROTOCOL.md: a \r before \n is ignored)
    } else if (lineLen >= MAX_LINE || c < 32 || c > 126) {
      skipping = true;  // too long or not ASCII: drop the rest of this line
      lineLen = 0;
    } else {
      line[lineLen++] = c;
    }
  }
}
