// teop_robot_ble.ino -- reference firmware for an ESP32 differential-drive robot speaking the
// teop line protocol, version 1 (firmware/PROTOCOL.md), over BLE: the Nordic UART Service.
// The host side is drivers/ble_robot.py (bleak): `driver = "ble"`, `options = { name = "teop-ble" }`
// or `{ address = "..." }` (`teop robot scan` lists the robots advertising the service).
//
// Same requests, replies and deadman as the Arduino sketch (firmware/teop_robot/teop_robot.ino);
// only the transport differs: the host writes request lines to RX (write without response,
// in pieces of at most MTU - 3 bytes), the robot notifies replies on TX in pieces of the same
// size, and both sides join the pieces at the newline.
//
// Board: any ESP32 with the Arduino core (arduino-esp32 2.x or 3.x, its bundled BLE library).
//   arduino-cli core install esp32:esp32
//   arduino-cli compile --fqbn esp32:esp32:esp32 firmware/teop_robot_ble
// Hardware (change the pin table to match yours):
//   TB6612 / L298N motor driver: PWM + two direction pins per wheel   -> wheels
//   two single-channel wheel encoders                                 -> odometry (degrees)
//   HC-SR04 ultrasonic ahead and one on the left (3.3 V echo divider!)-> ranges in cm
//   two TCRT5000 IR reflectance sensors on ADC1 pins                   -> the line pair
//   TCS3200 colour sensor (S0..S3, OUT)                                -> marker colour
//   SG90 servo                                                         -> the claw
//   battery through a 1:3 divider on an ADC1 pin                       -> millivolts

#include <Arduino.h>
#include <BLEDevice.h>
#include <BLEServer.h>
#include <BLEUtils.h>
#include <BLE2902.h>

static const char FIRMWARE[] = "0.4";
static const char NAME[] = "teop-ble";
static const char CAPS[] = "WCDLFIO";

#define NUS_SERVICE "6e400001-b5a3-f393-e0a9-e50e24dcca9e"
#define NUS_RX      "6e400002-b5a3-f393-e0a9-e50e24dcca9e"  // host writes
#define NUS_TX      "6e400003-b5a3-f393-e0a9-e50e24dcca9e"  // robot notifies

// --- pins (ADC1 only for analog: ADC2 is unusable while the radio is on) ------------------------
const uint8_t PIN_PWM_L = 25, PIN_IN1 = 26, PIN_IN2 = 27;   // left wheel
const uint8_t PIN_PWM_R = 14, PIN_IN3 = 12, PIN_IN4 = 13;   // right wheel
const uint8_t PIN_ENC_L = 18, PIN_ENC_R = 19;
const uint8_t PIN_TRIG = 5, PIN_ECHO_F = 17, PIN_ECHO_L = 16;
const uint8_t PIN_IR_L = 36, PIN_IR_R = 39, PIN_BATT = 34;   // ADC1, input only
const uint8_t PIN_CS_S0 = 21, PIN_CS_S1 = 22, PIN_CS_S2 = 23, PIN_CS_S3 = 4, PIN_CS_OUT = 35;
const uint8_t PIN_CLAW = 15;

const float DEG_PER_TICK = 360.0 / 20.0;        // a 20-slot encoder disc
const int IR_BLACK = 3400, IR_WHITE = 500;      // raw 12-bit ADC on the line and on the floor: calibrate
const uint8_t MAX_LINE = 96;
const uint16_t DEFAULT_MTU = 23, ATT_HEADER = 3;

volatile long ticksL = 0, ticksR = 0;
volatile int8_t dirL = 0, dirR = 0;
unsigned long deadmanAt = 0;  // millis() when the wheels stop by themselves (0: off)

BLEServer *server = nullptr;
BLECharacteristic *tx = nullptr;
volatile bool connected = false;
volatile uint16_t connId = 0;

// Request bytes arrive in the BLE task; the loop() task parses them.
QueueHandle_t rxQueue;

void IRAM_ATTR onTickL() { ticksL += dirL >= 0 ? 1 : -1; }
void IRAM_ATTR onTickR() { ticksR += dirR >= 0 ? 1 : -1; }

// --- CRC-8, polynomial 0x07 ------------------------------------------------------------------------
uint8_t crc8(const char *s, size_t n) {
  uint8_t crc = 0;
  for (size_t i = 0; i < n; i++) {
    crc ^= (uint8_t)s[i];
    for (uint8_t b = 0; b < 8; b++) crc = (crc & 0x80) ? (uint8_t)((crc << 1) ^ 0x07) : (uint8_t)(crc << 1);
  }
  return crc;
}

// One line out as notifications of at most MTU - 3 bytes (the host joins them at the newline).
void sendLine(const char *body) {
  if (!connected || tx == nullptr) return;
  char line[MAX_LINE + 8];
  int n = snprintf(line, sizeof line, "%s*%02X\n", body, crc8(body, strlen(body)));
  if (n <= 0) return;
  uint16_t mtu = server->getPeerMTU(connId);  // what the central negotiated (23 until it asks)
  size_t chunk = mtu > ATT_HEADER ? mtu - ATT_HEADER : DEFAULT_MTU - ATT_HEADER;
  for (size_t i = 0; i < (size_t)n; i += chunk) {
    size_t len = ((size_t)n - i < chunk) ? (size_t)n - i : chunk;
    tx->setValue((uint8_t *)line + i, len);
    tx->notify();
  }
}

void reply(uint8_t seq, const char *words) {
  if (seq == 0) return;  // sequence 0: no reply wanted
  char body[MAX_LINE];
  snprintf(body, sizeof body, "=%u %s", seq, words);
  sendLine(body);
}

// --- actuators and sensors ---------------------------------------------------------------------------
#if ESP_ARDUINO_VERSION_MAJOR >= 3
void pwmBegin(uint8_t pin, uint32_t hz, uint8_t bits) { ledcAttach(pin, hz, bits); }
void pwmWrite(uint8_t pin, uint32_t duty) { ledcWrite(pin, duty); }
#else
uint8_t channelOf(uint8_t pin) { return pin == PIN_PWM_L ? 0 : pin == PIN_PWM_R ? 1 : 2; }
void pwmBegin(uint8_t pin, uint32_t hz, uint8_t bits) { ledcSetup(channelOf(pin), hz, bits); ledcAttachPin(pin, channelOf(pin)); }
void pwmWrite(uint8_t pin, uint32_t duty) { ledcWrite(channelOf(pin), duty); }
#endif

void wheel(uint8_t pwm, uint8_t a, uint8_t b, int pct) {
  digitalWrite(a, pct > 0 ? HIGH : LOW);
  digitalWrite(b, pct < 0 ? HIGH : LOW);
  pwmWrite(pwm, (uint32_t)abs(pct) * 255 / 100);
}

void setWheels(int left, int right) {
  dirL = left > 0 ? 1 : left < 0 ? -1 : dirL;
  dirR = right > 0 ? 1 : right < 0 ? -1 : dirR;
  wheel(PIN_PWM_L, PIN_IN1, PIN_IN2, left);
  wheel(PIN_PWM_R, PIN_IN3, PIN_IN4, right);
}

void clawAngle(uint8_t deg) {  // 50 Hz, 16-bit: 544..2400 us of a 20000 us period
  uint32_t us = map(deg, 0, 180, 544, 2400);
  pwmWrite(PIN_CLAW, us * 65535UL / 20000UL);
}

int rangeCm(uint8_t echo) {
  digitalWrite(PIN_TRIG, LOW);
  delayMicroseconds(2);
  digitalWrite(PIN_TRIG, HIGH);
  delayMicroseconds(10);
  digitalWrite(PIN_TRIG, LOW);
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
  return pulseIn(PIN_CS_OUT, LOW, 4000UL);
}

char floorColour() {
  unsigned long r = colourPeriod(LOW, LOW), g = colourPeriod(HIGH, HIGH), b = colourPeriod(LOW, HIGH);
  if (!r || !g || !b) return 'N';
  unsigned long sum = r + g + b;
  if (sum > 2400) return 'K';
  if (sum < 450) return 'W';
  if (r < g && r < b) return (g < b * 9 / 10) ? 'Y' : 'R';
  if (g < r && g < b) return 'G';
  return 'B';
}

long batteryMv() { return (long)analogReadMilliVolts(PIN_BATT) * 3L; }

// --- requests (as teop_robot.ino handle()) -----------------------------------------------------------
void versionWords(char *out, size_t n, const char *head) {
  snprintf(out, n, "%s teop 1 %s %s %s %lu", head, FIRMWARE, NAME, CAPS, (unsigned long)millis());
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
    if (deadmanAt == 0 && (l || r)) deadmanAt = 1;
    reply(seq, "OK");
  } else if (!strcmp(cmd, "X")) {
    setWheels(0, 0);
    deadmanAt = 0;
    reply(seq, "OK");
  } else if (!strcmp(cmd, "C")) {
    if (args[0] != '0' && args[0] != '1') return reply(seq, "ER args");
    clawAngle(args[0] == '1' ? 150 : 40);
    delay(300);  // the reply says the motion is done
    reply(seq, "OK");
  } else if (!strcmp(cmd, "B")) {
    snprintf(out, sizeof out, "OK %ld", batteryMv());
    reply(seq, out);
  } else if (!strcmp(cmd, "S")) {
    noInterrupts();
    long tl = ticksL, tr = ticksR;
    interrupts();
    snprintf(out, sizeof out, "OK %d %d 255 %c %d %d 0 %ld %ld %ld", rangeCm(PIN_ECHO_F), rangeCm(PIN_ECHO_L),
             floorColour(), reflectPct(PIN_IR_L), reflectPct(PIN_IR_R), (long)(tl * DEG_PER_TICK),
             (long)(tr * DEG_PER_TICK), batteryMv());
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

// --- BLE -----------------------------------------------------------------------------------------------
class ServerEvents : public BLEServerCallbacks {
  void onConnect(BLEServer *s, esp_ble_gatts_cb_param_t *param) override {
    connId = param->connect.conn_id;
    connected = true;
  }
  void onDisconnect(BLEServer *s) override {
    connected = false;
    setWheels(0, 0);  // the host is gone: stop now rather than at the deadman
    deadmanAt = 0;
    BLEDevice::startAdvertising();  // be found again
  }
};

class RxEvents : public BLECharacteristicCallbacks {
  void onWrite(BLECharacteristic *c) override {
    auto v = c->getValue();  // one write: a piece of a line, or several (std::string in 2.x, String in 3.x)
    for (size_t i = 0; i < v.length(); i++) {
      char ch = v[i];
      xQueueSend(rxQueue, &ch, 0);  // full queue: the byte is dropped, the line fails its CRC
    }
  }
};

void setup() {
  pinMode(PIN_IN1, OUTPUT); pinMode(PIN_IN2, OUTPUT); pinMode(PIN_IN3, OUTPUT); pinMode(PIN_IN4, OUTPUT);
  pwmBegin(PIN_PWM_L, 20000, 8);
  pwmBegin(PIN_PWM_R, 20000, 8);
  pwmBegin(PIN_CLAW, 50, 16);
  pinMode(PIN_TRIG, OUTPUT); pinMode(PIN_ECHO_F, INPUT); pinMode(PIN_ECHO_L, INPUT);
  pinMode(PIN_CS_S0, OUTPUT); pinMode(PIN_CS_S1, OUTPUT); pinMode(PIN_CS_S2, OUTPUT); pinMode(PIN_CS_S3, OUTPUT);
  pinMode(PIN_CS_OUT, INPUT);
  digitalWrite(PIN_CS_S0, LOW);   // TCS3200 scaling 2 %, as the periods in floorColour() assume
  digitalWrite(PIN_CS_S1, HIGH);
  pinMode(PIN_ENC_L, INPUT_PULLUP); pinMode(PIN_ENC_R, INPUT_PULLUP);
  attachInterrupt(digitalPinToInterrupt(PIN_ENC_L), onTickL, RISING);
  attachInterrupt(digitalPinToInterrupt(PIN_ENC_R), onTickR, RISING);
  clawAngle(40);
  setWheels(0, 0);

  rxQueue = xQueueCreate(512, sizeof(char));
  BLEDevice::init(NAME);
  BLEDevice::setMTU(247);  // offer a large MTU; the central decides
  server = BLEDevice::createServer();
  server->setCallbacks(new ServerEvents());
  BLEService *nus = server->createService(NUS_SERVICE);
  tx = nus->createCharacteristic(NUS_TX, BLECharacteristic::PROPERTY_NOTIFY);
  tx->addDescriptor(new BLE2902());
  BLECharacteristic *rx = nus->createCharacteristic(
      NUS_RX, BLECharacteristic::PROPERTY_WRITE | BLECharacteristic::PROPERTY_WRITE_NR);
  rx->setCallbacks(new RxEvents());
  nus->start();
  BLEAdvertising *adv = BLEDevice::getAdvertising();
  adv->addServiceUUID(NUS_SERVICE);  // what `teop robot scan` and the driver look for
  adv->setScanResponse(true);
  BLEDevice::startAdvertising();
  // No HELLO here: nobody is connected at boot. The V reply's uptime tells the host we restarted.
}

char line[MAX_LINE + 1];
uint8_t lineLen = 0;
bool skipping = false;

void loop() {
  if (deadmanAt && (long)(millis() - deadmanAt) >= 0) {  // no motor command for too long: stop
    setWheels(0, 0);
    deadmanAt = 0;
  }
  char c;
  while (xQueueReceive(rxQueue, &c, 0) == pdTRUE) {
    if (c == '\n') {
      if (!skipping && lineLen) {
        if (line[lineLen - 1] == '\r') lineLen--;  // PROTOCOL.md: a \r before the \n is ignored
        line[lineLen] = 0;
        onLine(line, lineLen);
      }
      lineLen = 0;
      skipping = false;
    } else if (skipping) {
      continue;
    } else if (c == '\r' && lineLen < MAX_LINE) {
      line[lineLen++] = c;
    } else if (lineLen >= MAX_LINE || c < 32 || c > 126) {
      skipping = true;
      lineLen = 0;
    } else {
      line[lineLen++] = c;
    }
  }
  delay(1);
}
