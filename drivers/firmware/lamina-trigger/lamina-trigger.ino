// lamina-trigger: the trigger controller of a lamina rig, protocol version 1.
//
// Fires the camera's trigger input (pin 3) a set delay after the projector
// latches a pattern: on a rising edge of the latch input (pin 2, INT0) while
// armed, or on the host's FIRE command. Counts the pulses.
//
// The protocol (ASCII lines over USB serial, 115200 8N1) is specified in the
// crate docs of drivers/serial (lamina-driver-serial); src/sim.rs there is a
// line-for-line model of this sketch, tested against the host driver.
//
//   HELLO <v>     -> HELLO lamina-trigger 1 <firmware>   (ERR 4 if v != 1)
//   DELAY <us>    -> OK DELAY <us>      0..1000000
//   WIDTH <us>    -> OK WIDTH <us>      1..100000
//   ARM <n>       -> OK ARM <n>         0..1000000 (0 disarms)
//   FIRE          -> OK FIRE <count>    after the delay and the pulse
//   STATUS        -> OK STATUS armed=<n> count=<c> errors=<e> delay=<us> width=<us>
//   errors        -> ERR <code> <text>  1 unknown command, 2 bad argument,
//                                       3 out of range, 4 protocol version,
//                                       5 line too long
//
// Timing: pulses are timed with micros() (4 us resolution on 16 MHz AVR) and
// busy-waiting, so a pulse's width is exact to a few microseconds; latch
// edges are taken by an interrupt and served in loop() (latency: the time of
// one loop pass, a few microseconds when no line is being parsed).

#include <Arduino.h>

static const char FIRMWARE[] = "1.0.0";
static const unsigned long PROTOCOL = 1;

static const uint8_t LATCH_PIN = 2;    // projector trigger out (INT0), rising edge
static const uint8_t TRIGGER_PIN = 3;  // to the camera's opto-isolated input, active high
static const uint8_t LED_PIN = LED_BUILTIN;

static const unsigned long MAX_DELAY_US = 1000000UL;
static const unsigned long MAX_WIDTH_US = 100000UL;
static const unsigned long MAX_ARM = 1000000UL;
static const uint8_t MAX_LINE = 63;

static unsigned long delayUs = 0;
static unsigned long widthUs = 100;
static volatile unsigned long armed = 0;
static unsigned long count = 0;
static unsigned long errors = 0;
static volatile uint8_t latchEdges = 0;  // edges seen by the ISR, not yet served
static volatile bool overrun = false;    // an edge came while one was pending

static char line[MAX_LINE + 1];
static uint8_t lineLen = 0;
static bool lineTooLong = false;

static void onLatch() {
  if (armed == 0) return;
  if (latchEdges > 0) {
    overrun = true;
    return;
  }
  latchEdges = 1;
}

static void waitMicros(unsigned long us) {
  unsigned long start = micros();
  while (micros() - start < us) {
  }
}

static void pulse() {
  waitMicros(delayUs);
  digitalWrite(TRIGGER_PIN, HIGH);
  digitalWrite(LED_PIN, HIGH);
  waitMicros(widthUs);
  digitalWrite(TRIGGER_PIN, LOW);
  digitalWrite(LED_PIN, LOW);
  count++;
}

static void replyError(uint8_t code, const char *text, const char *arg) {
  errors++;
  Serial.print(F("ERR "));
  Serial.print(code);
  Serial.print(' ');
  Serial.print(text);
  if (arg) Serial.print(arg);
  Serial.print('\n');
}

// Parses the single decimal argument after the command word. Returns 0 on
// success, or the error code (2 bad argument, 3 out of range) already sent.
static uint8_t parseNumber(const char *word, char *args, unsigned long max, unsigned long *out) {
  while (*args == ' ') args++;
  if (*args == '\0') {
    replyError(2, word, " takes one number");
    return 2;
  }
  unsigned long value = 0;
  char *p = args;
  while (*p >= '0' && *p <= '9') {
    unsigned long next = value * 10 + (unsigned long)(*p - '0');
    if (next < value || next > 4000000000UL) {  // overflow guard
      replyError(3, word, " argument too large");
      return 3;
    }
    value = next;
    p++;
  }
  char *end = p;
  while (*p == ' ') p++;
  if (end == args || *p != '\0') {
    replyError(2, "not a number: ", args);
    return 2;
  }
  if (value > max) {
    replyError(3, word, " out of range");
    return 3;
  }
  *out = value;
  return 0;
}

static void replyOk(const char *word, unsigned long value) {
  Serial.print(F("OK "));
  Serial.print(word);
  Serial.print(' ');
  Serial.print(value);
  Serial.print('\n');
}

static void handleLine(char *text) {
  while (*text == ' ') text++;
  char *args = text;
  while (*args && *args != ' ') args++;
  bool hasArgs = false;
  if (*args) {
    *args++ = '\0';
    char *p = args;
    while (*p == ' ') p++;
    hasArgs = *p != '\0';
  }
  unsigned long n;
  if (strcmp(text, "HELLO") == 0) {
    if (parseNumber("HELLO", args, 0xFFFFFFFFUL, &n)) return;
    if (n != PROTOCOL) {
      errors++;
      Serial.print(F("ERR 4 protocol "));
      Serial.print(n);
      Serial.print(F(" not supported (have "));
      Serial.print(PROTOCOL);
      Serial.print(F(")\n"));
      return;
    }
    Serial.print(F("HELLO lamina-trigger "));
    Serial.print(PROTOCOL);
    Serial.print(' ');
    Serial.print(FIRMWARE);
    Serial.print('\n');
  } else if (strcmp(text, "DELAY") == 0) {
    if (parseNumber("DELAY", args, MAX_DELAY_US, &n)) return;
    delayUs = n;
    replyOk("DELAY", n);
  } else if (strcmp(text, "WIDTH") == 0) {
    if (parseNumber("WIDTH", args, MAX_WIDTH_US, &n)) return;
    if (n == 0) {
      replyError(3, "WIDTH 0 < 1", NULL);
      return;
    }
    widthUs = n;
    replyOk("WIDTH", n);
  } else if (strcmp(text, "ARM") == 0) {
    if (parseNumber("ARM", args, MAX_ARM, &n)) return;
    noInterrupts();
    armed = n;
    latchEdges = 0;
    interrupts();
    replyOk("ARM", n);
  } else if (strcmp(text, "FIRE") == 0) {
    if (hasArgs) {
      replyError(2, "FIRE takes no argument", NULL);
      return;
    }
    pulse();
    replyOk("FIRE", count);
  } else if (strcmp(text, "STATUS") == 0) {
    if (hasArgs) {
      replyError(2, "STATUS takes no argument", NULL);
      return;
    }
    Serial.print(F("OK STATUS armed="));
    Serial.print(armed);
    Serial.print(F(" count="));
    Serial.print(count);
    Serial.print(F(" errors="));
    Serial.print(errors);
    Serial.print(F(" delay="));
    Serial.print(delayUs);
    Serial.print(F(" width="));
    Serial.print(widthUs);
    Serial.print('\n');
  } else if (*text == '\0') {
    replyError(1, "empty line", NULL);
  } else {
    replyError(1, "unknown command ", text);
  }
}

void setup() {
  pinMode(TRIGGER_PIN, OUTPUT);
  digitalWrite(TRIGGER_PIN, LOW);
  pinMode(LED_PIN, OUTPUT);
  pinMode(LATCH_PIN, INPUT);
  attachInterrupt(digitalPinToInterrupt(LATCH_PIN), onLatch, RISING);
  Serial.begin(115200);
  Serial.print(F("# lamina-trigger "));
  Serial.print(FIRMWARE);
  Serial.print(F(" ready\n"));
}

void loop() {
  if (latchEdges) {
    pulse();
    noInterrupts();
    latchEdges = 0;
    if (armed > 0) armed--;
    if (overrun) {
      overrun = false;
      errors++;
    }
    interrupts();
  }
  while (Serial.available() > 0) {
    char c = (char)Serial.read();
    if (c == '\r') continue;
    if (c == '\n') {
      if (lineTooLong) {
        replyError(5, "line longer than 63 bytes", NULL);
      } else {
        line[lineLen] = '\0';
        handleLine(line);
      }
      lineLen = 0;
      lineTooLong = false;
      break;  // serve latch edges between lines
    }
    if (lineLen < MAX_LINE) {
      line[lineLen++] = c;
    } else {
      lineTooLong = true;
    }
  }
}
