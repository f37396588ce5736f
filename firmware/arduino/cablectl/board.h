// Board logic of cablectl (protocol.md §1.3-§1.5): handshake and state machine, message
// handling, telemetry scheduling, command watchdog, emergency-stop latch, soft limits and
// sensor-rail faults. Plain C++: it reaches the hardware only through hal.h and is handed
// the clock (`now_us`, the board's microsecond clock, wrapping at 2^32) by its caller, so
// the host harness runs exactly this code against a fake clock.
#ifndef CABLECTL_BOARD_H
#define CABLECTL_BOARD_H

#include <stdint.h>

#include "proto.h"

class Board {
  public:
    enum State { BOOT = 0, WAIT_HELLO = 1, ARMED = 2 };

    // Minimum spacing of the rate-limited replies (NACK ESTOP_LATCHED, FAULT RX_OVERFLOW).
    static const uint32_t REPEAT_GAP_US = 100000;
    // Line idle this long with bytes pending in the receiver: they are no frame's beginning
    // (a 64-byte frame takes 2.56 ms on the wire), so the receiver flushes them.
    static const uint32_t RX_STALL_US = 10000;
    // R-WATCHDOG: with bytes still arriving from the host (a garbled line), the command
    // watchdog waits this many times watchdog_ms for a valid MOTOR before it trips.
    static const uint8_t WATCHDOG_HARD_FACTOR = 3;

    Board();

    // After reset: outputs 0, IDENTIFY sent (unsolicited), and FAULT HW_RESET when
    // `reset_cause` has the watchdog bit. Leaves the board in WAIT_HELLO.
    void begin(uint32_t now_us, uint8_t reset_cause, uint32_t build_id);

    // One pass of the main loop. The timers come first (protocol.md §1.5): the command
    // watchdog, then the sample schedule (a due instant starts the next acquisition before the
    // finished one is processed: safety rules, FAULTs, TELEMETRY); then the received bytes,
    // the RX stall flush and RX overflow.
    void poll(uint32_t now_us);
    // The two halves of poll(), for a main loop that reads the clock before each: the timers,
    // then the input (which checks the command watchdog again first, so a stall between the
    // two halves cannot let a late MOTOR hide a watchdog trip).
    void poll_timers(uint32_t now_us);
    void poll_input(uint32_t now_us);

    // Microseconds from `now_us` until the board next has something to do on its own (a
    // sample instant, the command watchdog, the RX stall flush); 0 if it is due. The main loop
    // may sleep (idle) when this is long, since any interrupt (RX, ADC, timer) wakes it.
    uint32_t quiet_us(uint32_t now_us) const;

    // Read-only views for the harness.
    State state() const { return state_; }
    const int16_t* applied() const { return applied_; }
    const proto::Config& config() const { return cfg_; }
    const proto::Counters& rx_counters() const { return decoder_.counters(); }
    uint8_t state_flags() const;
    uint32_t telemetry_dropped() const { return telemetry_dropped_; }

  private:
    void drain_decoder(uint32_t now_us);
    void release_estop_cut();
    void handle_frame(const proto::FrameView& f, uint32_t now_us);
    void on_sample(const uint16_t sums[proto::CHANNELS], uint8_t k, uint32_t time_us);
    void check_watchdog(uint32_t now_us);
    int32_t watchdog_due_us(uint32_t now_us) const;
    void schedule_sample(uint32_t now_us);
    void apply_outputs();
    void zero_outputs_now();
    void advance_sample_time();
    void restart_sample_grid(uint32_t now_us);
    void choose_adc_clock();

    bool send(uint8_t type, const uint8_t* payload, uint8_t n, bool droppable);
    void send_identify();
    void send_ack(const proto::FrameView& f);
    void send_nack(const proto::FrameView& f, uint8_t code);
    void send_fault(uint8_t code, uint8_t channel, uint16_t detail, uint32_t time_us);
    void send_telemetry(uint32_t time_us);

    proto::Decoder decoder_;
    proto::Config cfg_;
    State state_;
    uint8_t tx_seq_;
    uint8_t reset_cause_;
    uint32_t build_id_;

    int16_t commanded_[proto::CHANNELS];  // last accepted MOTOR (0 after HELLO/ESTOP/CLEAR)
    int16_t applied_[proto::CHANNELS];    // after every safety rule: what the pins get
    uint16_t raw_[proto::CHANNELS];       // latest sample, raw units
    bool have_raw_;                       // a sample exists since arming

    bool estop_;
    bool estop_cut_;          // the RX interrupt switched the outputs off for an ESTOP ...
    uint8_t estop_frames_;    // ... and the decoder has accepted this many ESTOPs ...
    uint8_t estop_frames_at_cut_;  // ... of which this many before that byte
    bool estop_button_;  // the latest sample read every channel at the low rail (the button)
    proto::ChannelMask low_seen_mask_;  // channels at the low rail in the latest sample (R-RAIL-CONFIRM)
    proto::ChannelMask suspect_mask_;   // newly at the low rail, unconfirmed: held at 0, not latched
    bool watchdog_tripped_;
    bool watchdog_armed_;  // a valid MOTOR since the latest HELLO: only then can it trip
    proto::ChannelMask rail_mask_;
    proto::ChannelMask limit_mask_;
    proto::ChannelMask at_max_mask_;  // held at soft_max until back inside by SOFT_LIMIT_HYSTERESIS
    proto::ChannelMask at_min_mask_;  // held at soft_min likewise
    uint8_t last_motor_seq_;
    uint32_t last_motor_us_;

    // Sampling: instants are t0 + k / sample_rate_hz on the board clock (exact on average:
    // the period's remainder is carried), t0 the boot or the CONFIG that changed the rate;
    // the acquisition runs in the background.
    bool sampling_;
    bool adc_fast_;             // 250 kHz ADC clock: 6 x (oversample + 1) conversions fit
    uint8_t acq_oversample_;
    uint32_t sample_time_us_;   // board_time_us at which the acquisition in progress started
    uint32_t next_sample_us_;
    uint16_t next_sample_frac_;  // remainder of 1e6 / rate carried between periods

    bool rx_overflow_since_telemetry_;
    bool estop_nack_blocked_;
    uint32_t estop_nack_us_;
    bool overflow_fault_blocked_;
    uint32_t overflow_fault_us_;
    uint32_t telemetry_dropped_;
    uint32_t last_rx_us_;  // a byte was last taken from the receive buffer (R-WATCHDOG)
};

#endif  // CABLECTL_BOARD_H
