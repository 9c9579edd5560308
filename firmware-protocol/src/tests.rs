//! Crate-level tests: golden encodings, round trips, robustness and the vector files.

use alloc::string::{String, ToString};
use alloc::vec;
use alloc::vec::Vec;
use proptest::prelude::*;
use proptest::test_runner::RngSeed;

use crate::vectors::{self, Direction, Step};
use crate::*;

fn caps() -> Capabilities {
    Capabilities {
        firmware: FwText::from_str("btfrig-sim").unwrap(),
        version: FwText::from_str("0.1.0").unwrap(),
        proto: 1,
        heights: 6,
        lamps: 6,
        res_mdeg: 10,
        min: Millideg(-180_000),
        max: Millideg(180_000),
        speed: 30_000,
        accel: 60_000,
        settle_ms: 200,
        warmup_ms: 300,
    }
}

fn req(seq: u16, command: Command) -> Request {
    Request { seq, command }
}

fn ok(seq: u16, body: OkBody) -> DeviceLine {
    DeviceLine::Reply(Reply {
        seq,
        result: Ok(body),
    })
}

fn err(seq: u16, e: ErrorReply) -> DeviceLine {
    DeviceLine::Reply(Reply {
        seq,
        result: Err(e),
    })
}

fn ev(seq: u16, kind: EventKind) -> DeviceLine {
    DeviceLine::Event(Event { seq, kind })
}

/// One golden line per request kind. `4 HOME *E1` and `5 STAT *E0` were cross-checked with an
/// independent CRC-8/SMBUS implementation (Python, bit by bit).
fn golden_requests() -> Vec<(Request, &'static str)> {
    use Command::*;
    vec![
        (req(1, Hello { proto: 1 }), "1 HELLO 1 *1E"),
        (req(4, Home), "4 HOME *E1"),
        (req(5, Status), "5 STAT *E0"),
        (
            req(
                3,
                Move {
                    angle: Millideg(-85_000),
                },
            ),
            "3 MOVE -85.000 *BA",
        ),
        (
            req(
                3,
                Move {
                    angle: Millideg(-500),
                },
            ),
            "3 MOVE -0.500 *B4",
        ),
        (
            req(
                7,
                Lamp {
                    height: 2,
                    on: true,
                },
            ),
            "7 LAMP 2 ON *AD",
        ),
        (
            req(
                11,
                Lamp {
                    height: 5,
                    on: false,
                },
            ),
            "11 LAMP 5 OFF *C2",
        ),
        (req(9, Trigger { ms: 50 }), "9 TRIG 50 *26"),
        (req(4, Stop), "4 STOP *03"),
        (req(65535, Reset), "65535 RESET *7C"),
    ]
}

fn golden_device() -> Vec<(DeviceLine, &'static str)> {
    let status = Status {
        angle: Millideg(-85_000),
        homed: true,
        moving: false,
        lamp: Some(2),
        ready: true,
        estop: false,
        fault: Some(FaultCode::Stall),
        trig: 1,
    };
    vec![
        (
            ok(1, OkBody::Hello(caps())),
            "1 OK HELLO fw=btfrig-sim/0.1.0 proto=1 heights=6 lamps=6 res=10 min=-180.000 max=180.000 speed=30.000 accel=60.000 settle=200 warmup=300 *D2",
        ),
        (ok(4, OkBody::Home), "4 OK HOME *1B"),
        (ok(5, OkBody::Move), "5 OK MOVE *EC"),
        (ok(7, OkBody::Lamp), "7 OK LAMP *8F"),
        (ok(9, OkBody::Trigger { count: 1 }), "9 OK TRIG n=1 *2B"),
        (
            ok(10, OkBody::Status(status)),
            "10 OK STAT angle=-85.000 homed=1 moving=0 lamp=2 ready=1 estop=0 fault=1 trig=1 *01",
        ),
        (ok(4, OkBody::Stop), "4 OK STOP *F9"),
        (ok(8, OkBody::Reset), "8 OK RESET *F9"),
        (err(0, ErrorReply::new(ErrorCode::Checksum)), "0 ERR 1 CHECKSUM *05"),
        (err(1, ErrorReply::version(1)), "1 ERR 8 VERSION proto=1 *CA"),
        (
            err(5, ErrorReply::with_detail(ErrorCode::Argument, "height")),
            "5 ERR 4 ARGUMENT height *05",
        ),
        (
            ev(1, EventKind::Done { motion: Motion::Home, angle: Millideg(0) }),
            "!1 DONE HOME angle=0.000 *59",
        ),
        (
            ev(2, EventKind::Done { motion: Motion::Move, angle: Millideg(-85_000) }),
            "!2 DONE MOVE angle=-85.000 *C8",
        ),
        (
            ev(2, EventKind::Limit { side: Side::Max, angle: Millideg(165_250) }),
            "!2 LIMIT side=max angle=165.250 *98",
        ),
        (
            ev(2, EventKind::Fault { fault: FaultCode::Stall }),
            "!2 FAULT code=1 name=STALL *C4",
        ),
        (ev(1, EventKind::LampFail { height: 4 }), "!1 LAMP_FAIL h=4 *C9"),
        (ev(3, EventKind::LampReady { height: 2 }), "!3 LAMP_READY h=2 *F3"),
    ]
}

#[test]
fn golden_request_bytes_and_round_trip() {
    for (msg, line) in golden_requests() {
        let mut buf = [0u8; MAX_REQUEST_LINE + 1];
        let n = msg.encode(&mut buf).unwrap();
        assert_eq!(core::str::from_utf8(&buf[..n - 1]), Ok(line), "{msg:?}");
        assert_eq!(buf[n - 1], b'\n');
        assert_eq!(msg.to_line().unwrap(), line);
        assert_eq!(Request::decode(line.as_bytes()), Ok(msg), "{line}");
    }
}

#[test]
fn golden_device_bytes_and_round_trip() {
    for (msg, line) in golden_device() {
        let mut buf = [0u8; MAX_DEVICE_LINE + 1];
        let n = msg.encode(&mut buf).unwrap();
        assert_eq!(core::str::from_utf8(&buf[..n - 1]), Ok(line), "{msg:?}");
        assert_eq!(buf[n - 1], b'\n');
        assert_eq!(msg.to_line().unwrap(), line);
        assert_eq!(DeviceLine::decode(line.as_bytes()), Ok(msg), "{line}");
    }
}

#[test]
fn golden_checksums_match_their_content() {
    let all = golden_requests()
        .into_iter()
        .map(|(_, l)| l)
        .chain(golden_device().into_iter().map(|(_, l)| l));
    for line in all {
        let (content, cc) = line.rsplit_once(" *").unwrap();
        assert_eq!(
            u8::from_str_radix(cc, 16).unwrap(),
            crc8(content.as_bytes()),
            "{line}"
        );
        assert_eq!(seal_line(content), line);
    }
}

#[test]
fn crlf_is_tolerated_and_seal_appends() {
    assert_eq!(Request::decode(b"4 HOME *E1\r"), Ok(req(4, Command::Home)));
    let mut buf = [0u8; 16];
    let n = seal(b"4 HOME", &mut buf).unwrap();
    assert_eq!(&buf[..n], b"4 HOME *E1\n");
    assert_eq!(
        seal(b"4 HOME", &mut buf[..5]),
        Err(EncodeError::BufferTooSmall)
    );
}

#[test]
fn encoder_refuses_what_the_wire_cannot_carry() {
    let mut buf = [0u8; MAX_DEVICE_LINE + 1];
    let bad = |r: Request| r.encode(&mut [0u8; 128]).unwrap_err();
    assert_eq!(
        bad(req(0, Command::Home)),
        EncodeError::InvalidField { field: "seq" }
    );
    assert_eq!(
        bad(req(
            1,
            Command::Lamp {
                height: 6,
                on: true
            }
        )),
        EncodeError::InvalidField { field: "height" }
    );
    assert_eq!(
        bad(req(1, Command::Trigger { ms: 0 })),
        EncodeError::InvalidField { field: "ms" }
    );
    assert_eq!(
        bad(req(1, Command::Trigger { ms: 1001 })),
        EncodeError::InvalidField { field: "ms" }
    );
    assert_eq!(
        bad(req(1, Command::Hello { proto: 0 })),
        EncodeError::InvalidField { field: "proto" }
    );
    assert_eq!(
        req(1, Command::Home).encode(&mut buf[..4]),
        Err(EncodeError::BufferTooSmall)
    );
    // OK replies need a real seq; ERR may use 0.
    assert_eq!(
        ok(0, OkBody::Home).encode(&mut buf),
        Err(EncodeError::InvalidField { field: "seq" })
    );
    let mut c = caps();
    c.firmware = FwText::from_str("a/b").unwrap();
    assert_eq!(
        ok(1, OkBody::Hello(c)).encode(&mut buf),
        Err(EncodeError::InvalidField { field: "fw" })
    );
    // The longest possible HELLO reply does not fit a device line: refused, not truncated.
    let mut c = caps();
    c.firmware = FwText::from_str("aaaaaaaaaaaaaaaa").unwrap();
    c.version = FwText::from_str("bbbbbbbbbbbbbbbb").unwrap();
    c.min = Millideg(i32::MIN);
    c.max = Millideg(i32::MIN);
    c.speed = u32::MAX;
    c.accel = u32::MAX;
    c.res_mdeg = u32::MAX;
    c.settle_ms = u32::MAX;
    c.warmup_ms = u32::MAX;
    assert!(matches!(
        ok(65535, OkBody::Hello(c)).encode(&mut buf),
        Err(EncodeError::TooLong { .. })
    ));
}

#[test]
fn decode_error_replies() {
    let e = Request::decode(b"5 LAMP 6 ON *CB").unwrap_err();
    assert_eq!(
        e,
        DecodeError::BadArgument {
            seq: 5,
            field: "height"
        }
    );
    assert_eq!(e.seq(), Some(5));
    assert_eq!(e.error_code(), Some(ErrorCode::Argument));
    assert_eq!(
        e.reply().unwrap().to_line().unwrap(),
        "5 ERR 4 ARGUMENT height *05"
    );
    let e = Request::decode(b"4 HOME *E2").unwrap_err();
    assert_eq!(
        e,
        DecodeError::BadChecksum {
            expected: 0xE1,
            found: 0xE2
        }
    );
    assert_eq!(e.seq(), None);
    assert_eq!(
        e.reply().unwrap().to_line().unwrap(),
        "0 ERR 1 CHECKSUM *05"
    );
    assert_eq!(Request::decode(b"").unwrap_err().reply(), None);
    // Display is lowercase and names the problem.
    assert_eq!(
        std::format!(
            "{}",
            DecodeError::BadChecksum {
                expected: 0xE1,
                found: 0xE2
            }
        ),
        "line checksum is E2 but its content gives E1"
    );
}

// ---- strategies ----

fn token16() -> impl Strategy<Value = FwText> {
    "[A-Za-z0-9._+-]{1,16}".prop_map(|s| FwText::from_str(&s).unwrap())
}

fn angle() -> impl Strategy<Value = Millideg> {
    prop_oneof![
        any::<i32>().prop_map(Millideg),
        (-360_000i32..360_000).prop_map(Millideg)
    ]
}

fn seq() -> impl Strategy<Value = u16> {
    1u16..=u16::MAX
}

fn command() -> impl Strategy<Value = Command> {
    prop_oneof![
        (1u16..=u16::MAX).prop_map(|proto| Command::Hello { proto }),
        Just(Command::Home),
        angle().prop_map(|angle| Command::Move { angle }),
        (0u8..LAMPS, any::<bool>()).prop_map(|(height, on)| Command::Lamp { height, on }),
        (1u16..=TRIGGER_MS_MAX).prop_map(|ms| Command::Trigger { ms }),
        Just(Command::Status),
        Just(Command::Stop),
        Just(Command::Reset),
    ]
}

fn request() -> impl Strategy<Value = Request> {
    (seq(), command()).prop_map(|(seq, command)| Request { seq, command })
}

fn capabilities() -> impl Strategy<Value = Capabilities> {
    (
        (
            token16(),
            token16(),
            any::<u16>(),
            any::<u8>(),
            any::<u8>(),
            0u32..100_000,
        ),
        (
            angle(),
            angle(),
            0u32..10_000_000,
            0u32..10_000_000,
            0u32..100_000,
            0u32..100_000,
        ),
    )
        .prop_map(
            |(
                (firmware, version, proto, heights, lamps, res_mdeg),
                (min, max, speed, accel, settle_ms, warmup_ms),
            )| {
                Capabilities {
                    firmware: FwText::from_str(firmware.as_str().split('/').next().unwrap_or("x"))
                        .unwrap_or(firmware),
                    version,
                    proto,
                    heights,
                    lamps,
                    res_mdeg,
                    min,
                    max,
                    speed,
                    accel,
                    settle_ms,
                    warmup_ms,
                }
            },
        )
}

fn status() -> impl Strategy<Value = Status> {
    (
        angle(),
        any::<[bool; 4]>(),
        proptest::option::of(0u8..LAMPS),
        proptest::option::of(proptest::sample::select(FaultCode::ALL.to_vec())),
        any::<u32>(),
    )
        .prop_map(|(angle, b, lamp, fault, trig)| Status {
            angle,
            homed: b[0],
            moving: b[1],
            lamp,
            ready: b[2],
            estop: b[3],
            fault,
            trig,
        })
}

fn ok_body() -> impl Strategy<Value = OkBody> {
    prop_oneof![
        capabilities().prop_map(OkBody::Hello),
        Just(OkBody::Home),
        Just(OkBody::Move),
        Just(OkBody::Lamp),
        any::<u32>().prop_map(|count| OkBody::Trigger { count }),
        status().prop_map(OkBody::Status),
        Just(OkBody::Stop),
        Just(OkBody::Reset),
    ]
}

fn error_reply() -> impl Strategy<Value = ErrorReply> {
    (
        proptest::sample::select(ErrorCode::ALL.to_vec()),
        proptest::option::of("[!-)+-~]{1,24}"),
    )
        .prop_map(|(code, detail)| match detail {
            Some(d) => ErrorReply::with_detail(code, &d),
            None => ErrorReply::new(code),
        })
}

fn event_kind() -> impl Strategy<Value = EventKind> {
    prop_oneof![
        (any::<bool>(), angle()).prop_map(|(h, angle)| EventKind::Done {
            motion: if h { Motion::Home } else { Motion::Move },
            angle
        }),
        (any::<bool>(), angle()).prop_map(|(m, angle)| EventKind::Limit {
            side: if m { Side::Min } else { Side::Max },
            angle
        }),
        proptest::sample::select(FaultCode::ALL.to_vec())
            .prop_map(|fault| EventKind::Fault { fault }),
        (0u8..LAMPS).prop_map(|height| EventKind::LampFail { height }),
        (0u8..LAMPS).prop_map(|height| EventKind::LampReady { height }),
    ]
}

fn device_line() -> impl Strategy<Value = DeviceLine> {
    prop_oneof![
        (seq(), ok_body()).prop_map(|(seq, b)| ok(seq, b)),
        (any::<u16>(), error_reply()).prop_map(|(seq, e)| err(seq, e)),
        (seq(), event_kind()).prop_map(|(seq, k)| ev(seq, k)),
    ]
}

/// Lines built from protocol-ish tokens and sealed with a correct checksum, so that decoding
/// gets past the checksum and exercises the token parsers.
fn sealed_soup() -> impl Strategy<Value = Vec<u8>> {
    let tok = prop_oneof![
        Just("HELLO".to_string()),
        Just("MOVE".to_string()),
        Just("LAMP".to_string()),
        Just("TRIG".to_string()),
        Just("OK".to_string()),
        Just("ERR".to_string()),
        Just("DONE".to_string()),
        Just("STAT".to_string()),
        Just("ON".to_string()),
        Just("!3".to_string()),
        Just("".to_string()),
        "[0-9]{1,6}",
        "-?[0-9]{1,4}\\.[0-9]{2,4}",
        "[a-z]{1,6}=[-0-9./a-zA-Z]{0,8}",
        "[ -~]{0,6}",
    ];
    (proptest::collection::vec(tok, 0..12), any::<bool>()).prop_map(|(toks, v2)| {
        let content = toks.join(" ");
        let checksum = if v2 { Checksum::Crc16 } else { Checksum::Crc8 };
        seal_line_as(&content, checksum).into_bytes()
    })
}

/// `cases`, or `BTFRIG_FUZZ_CASES` when set (longer fuzzing runs: `scripts/fuzz`).
fn cfg(cases: u32, seed: u64) -> ProptestConfig {
    let cases = std::env::var("BTFRIG_FUZZ_CASES")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(cases);
    ProptestConfig {
        cases,
        rng_seed: RngSeed::Fixed(seed),
        failure_persistence: None,
        ..ProptestConfig::default()
    }
}

proptest! {
    #![proptest_config(cfg(1024, 1))]

    #[test]
    fn request_round_trip(r in request()) {
        let line = r.to_line().unwrap();
        prop_assert!(line.len() <= MAX_REQUEST_LINE);
        prop_assert_eq!(Request::decode(line.as_bytes()), Ok(r));
    }

    #[test]
    fn device_line_round_trip(d in device_line()) {
        match d.to_line() {
            Ok(line) => {
                prop_assert!(line.len() <= MAX_DEVICE_LINE);
                prop_assert_eq!(DeviceLine::decode(line.as_bytes()), Ok(d));
            }
            // Only a HELLO with extreme values may be too long.
            Err(e) => prop_assert!(
                matches!((e, d), (EncodeError::TooLong { .. }, DeviceLine::Reply(Reply { result: Ok(OkBody::Hello(_)), .. }))),
                "{:?} for {:?}", e, d
            ),
        }
    }

    #[test]
    fn arbitrary_bytes_never_panic(bytes in proptest::collection::vec(any::<u8>(), 0..250)) {
        check_any_input(&bytes)?;
    }

    #[test]
    fn sealed_token_soup_is_typed(bytes in sealed_soup()) {
        check_any_input(&bytes)?;
    }

    /// A valid multi-line stream, split at every point, gives the same lines.
    #[test]
    fn stream_split_anywhere(lines in proptest::collection::vec(device_line(), 1..5), crlf in any::<bool>()) {
        let mut stream = Vec::new();
        let mut expected = Vec::new();
        for l in &lines {
            if let Ok(text) = l.to_line() {
                stream.extend_from_slice(text.as_bytes());
                stream.extend_from_slice(if crlf { b"\r\n" } else { b"\n" });
                expected.push(text.into_bytes());
            }
        }
        for cut in 0..=stream.len() {
            let mut acc = LineAccumulator::<MAX_DEVICE_LINE>::new();
            let mut got = Vec::new();
            for chunk in [&stream[..cut], &stream[cut..]] {
                let mut input = chunk;
                loop {
                    match acc.next_frame(&mut input) {
                        Frame::Incomplete => break,
                        Frame::Line(l) => got.push(l.to_vec()),
                        Frame::Overlong => prop_assert!(false, "overlong at cut {}", cut),
                    }
                }
            }
            prop_assert_eq!(&got, &expected, "cut at {}", cut);
            prop_assert!(!acc.has_partial());
        }
    }
}

/// Decoding any input gives a value or a typed error; canonical requests re-encode byte for
/// byte; a device's error reply always encodes within the limits.
fn check_any_input(bytes: &[u8]) -> Result<(), TestCaseError> {
    match Request::decode(bytes) {
        Ok(r) => {
            let line = r.to_line().unwrap();
            let trimmed = bytes.strip_suffix(b"\r").unwrap_or(bytes);
            prop_assert_eq!(line.as_bytes(), trimmed);
        }
        Err(e) => {
            if let Some(reply) = e.reply() {
                let line = reply.to_line().unwrap();
                prop_assert!(line.len() <= MAX_DEVICE_LINE);
                prop_assert_eq!(
                    DeviceLine::decode(line.as_bytes()),
                    Ok(DeviceLine::Reply(reply))
                );
            } else {
                prop_assert_eq!(e, DecodeError::Empty);
            }
        }
    }
    if let Ok(d) = DeviceLine::decode(bytes) {
        // Tolerant decoding (unknown keys, key order) still yields an encodable message that
        // decodes to itself.
        let line = d.to_line().unwrap();
        prop_assert_eq!(DeviceLine::decode(line.as_bytes()), Ok(d));
    }
    // Protocol 2, and the session rules: the same guarantees with CRC-16.
    for checksum in [Checksum::Crc8, Checksum::Crc16] {
        if let Ok(r) = Request::decode_in_session(bytes, checksum) {
            let sealed = if matches!(r.command, Command::Hello { .. }) {
                Checksum::of_line(bytes).unwrap_or(Checksum::Crc8)
            } else {
                checksum
            };
            let line = r.to_line_as(sealed).unwrap();
            let trimmed = bytes.strip_suffix(b"\r").unwrap_or(bytes);
            prop_assert_eq!(line.as_bytes(), trimmed);
        }
        if let Ok(d) = DeviceLine::decode_as(bytes, checksum) {
            let line = d.to_line_as(checksum).unwrap();
            prop_assert_eq!(DeviceLine::decode_as(line.as_bytes(), checksum), Ok(d));
        }
    }
    if let Ok(d) = DeviceLine::decode_any(bytes) {
        let c = Checksum::of_line(bytes).unwrap_or(Checksum::Crc8);
        prop_assert_eq!(
            DeviceLine::decode_as(&d.to_line_as(c).unwrap().into_bytes(), c),
            Ok(d)
        );
    }
    Ok(())
}

// ---- vector files ----

fn text_of(line: &str) -> &[u8] {
    line.as_bytes()
}

/// The last request of an exchange: decoded, as text, the cache's stored reply, reused?
type Sent = (Result<Request, DecodeError>, String, Option<Vec<u8>>, bool);

/// The checksum a vector line is sealed with (by its form; malformed lines count as CRC-8).
fn form(line: &str) -> Checksum {
    Checksum::of_line(line.as_bytes()).unwrap_or(Checksum::Crc8)
}

fn is_hello(r: &Result<Request, DecodeError>) -> bool {
    matches!(
        r,
        Ok(Request {
            command: Command::Hello { .. },
            ..
        })
    )
}

/// Every exchange of a vector file: each line decodes under the session's rules (a host seals
/// HELLO with CRC-8; an OK HELLO is sealed with the checksum of the protocol it agrees, an ERR
/// to a HELLO with CRC-8; everything else with the session's checksum), re-encodes byte for
/// byte, and resends agree with the device's replay cache. Returns the step counts.
fn check_exchanges(text: &str) -> [usize; 4] {
    let exchanges = vectors::parse_exchanges(text).unwrap();
    let mut counts = [0usize; 4];
    for ex in &exchanges {
        let mut cache = ReplayCache::new();
        let mut session = Checksum::Crc8;
        // The last request sent, and what the cache said about it.
        let mut last: Option<Sent> = None;
        for step in &ex.steps {
            match step {
                Step::Send(line) => {
                    counts[0] += 1;
                    let decoded = Request::decode_in_session(text_of(line), session);
                    let (mut repeat, mut reused) = (None, false);
                    if let Ok(r) = &decoded {
                        let want = if is_hello(&decoded) {
                            Checksum::Crc8
                        } else {
                            session
                        };
                        assert_eq!(form(line), want, "{}: {line} sealed", ex.title);
                        assert_eq!(
                            &r.to_line_as(want).unwrap(),
                            line,
                            "{}: re-encode",
                            ex.title
                        );
                        if matches!(r.command, Command::Hello { .. }) {
                            cache.clear();
                        } else {
                            match cache.lookup(r.seq, text_of(line)) {
                                Lookup::New => {}
                                Lookup::Repeat(b) => repeat = Some(b.to_vec()),
                                Lookup::Reused | Lookup::Stale => reused = true,
                            }
                        }
                    }
                    last = Some((decoded, line.clone(), repeat, reused));
                }
                Step::Reply(line) => {
                    counts[1] += 1;
                    let after_hello = last.as_ref().is_some_and(|(r, ..)| is_hello(r));
                    let d = if after_hello {
                        DeviceLine::decode_any(text_of(line))
                    } else {
                        DeviceLine::decode_as(text_of(line), session)
                    }
                    .unwrap_or_else(|e| panic!("{}: {line}: {e}", ex.title));
                    assert_eq!(
                        &d.to_line_as(form(line)).unwrap(),
                        line,
                        "{}: re-encode",
                        ex.title
                    );
                    let DeviceLine::Reply(reply) = d else {
                        panic!("{}: {line} is not a reply", ex.title)
                    };
                    let Some((sent, sent_line, repeat, reused)) = last.take() else {
                        panic!("{}: reply {line} before any request", ex.title)
                    };
                    match &reply.result {
                        Ok(OkBody::Hello(c)) => {
                            session = Checksum::for_proto(c.proto);
                            assert_eq!(form(line), session, "{}: {line}", ex.title);
                        }
                        Err(_) if after_hello => {
                            assert_eq!(form(line), Checksum::Crc8, "{}: {line}", ex.title)
                        }
                        _ => {}
                    }
                    match sent {
                        Err(e) => assert_eq!(e.reply(), Some(reply), "{}: {sent_line}", ex.title),
                        Ok(r) => {
                            assert_eq!(reply.seq, r.seq, "{}: {line}", ex.title);
                            if let Ok(body) = &reply.result {
                                assert!(body.answers(&r.command), "{}: {line}", ex.title);
                            }
                            let mut bytes = line.clone().into_bytes();
                            bytes.push(b'\n');
                            if let Some(stored) = repeat {
                                assert_eq!(stored, bytes, "{}: resend of {sent_line}", ex.title);
                            } else if reused {
                                assert_eq!(
                                    reply.result,
                                    Err(ErrorReply::new(ErrorCode::SeqReused))
                                );
                            } else {
                                assert_ne!(
                                    reply.result,
                                    Err(ErrorReply::new(ErrorCode::SeqReused)),
                                    "{}: {sent_line} is new",
                                    ex.title
                                );
                                assert!(cache.store(r.seq, sent_line.as_bytes(), &bytes));
                            }
                        }
                    }
                }
                Step::Event(line) => {
                    counts[2] += 1;
                    let d = DeviceLine::decode_as(text_of(line), session)
                        .unwrap_or_else(|e| panic!("{}: {line}: {e}", ex.title));
                    assert!(matches!(d, DeviceLine::Event(_)), "{}: {line}", ex.title);
                    assert_eq!(
                        &d.to_line_as(session).unwrap(),
                        line,
                        "{}: re-encode",
                        ex.title
                    );
                }
                Step::Tolerate { line, canonical } => {
                    counts[3] += 1;
                    let a = DeviceLine::decode_any(text_of(line)).unwrap();
                    if let DeviceLine::Reply(reply) = &a {
                        let Some((Ok(r), ..)) = last.take() else {
                            panic!("{}: reply {line} without its request", ex.title)
                        };
                        assert_eq!(reply.seq, r.seq, "{}: {line}", ex.title);
                    }
                    let b = DeviceLine::decode_any(text_of(canonical)).unwrap();
                    assert_eq!(a, b, "{}: {line}", ex.title);
                    assert_eq!(&b.to_line_as(form(canonical)).unwrap(), canonical);
                    assert_ne!(line, canonical);
                }
            }
        }
        assert!(last.is_none(), "{}: last request has no reply", ex.title);
    }
    counts
}

#[test]
fn exchanges_decode_reencode_and_agree_with_the_replay_cache() {
    let exchanges = vectors::parse_exchanges(vectors::EXCHANGES).unwrap();
    assert!(exchanges.len() >= 10, "only {} exchanges", exchanges.len());
    let counts = check_exchanges(vectors::EXCHANGES);
    assert!(counts.iter().all(|&c| c > 0), "{counts:?}");
    // Protocol 1 is CRC-8 throughout.
    for l in vectors::EXCHANGES.lines().filter(|l| !l.starts_with('#')) {
        if let Some((_, line)) = l.split_once(' ') {
            assert_ne!(
                Checksum::of_line(line.as_bytes()),
                Some(Checksum::Crc16),
                "{l}"
            );
        }
    }
}

#[test]
fn protocol_2_exchanges_decode_reencode_and_agree_with_the_replay_cache() {
    let exchanges = vectors::parse_exchanges(vectors::EXCHANGES_V2).unwrap();
    assert!(exchanges.len() >= 5, "only {} exchanges", exchanges.len());
    let counts = check_exchanges(vectors::EXCHANGES_V2);
    assert!(counts[..3].iter().all(|&c| c > 0), "{counts:?}");
    let crc16_lines = vectors::EXCHANGES_V2
        .lines()
        .filter(|l| l.ends_with(|c: char| c.is_ascii_hexdigit()))
        .filter(|l| Checksum::of_line(l.as_bytes()) == Some(Checksum::Crc16))
        .count();
    assert!(crc16_lines >= 40, "only {crc16_lines} CRC-16 lines");
}

#[test]
fn malformed_vectors_give_the_stated_errors_and_replies() {
    let cases = vectors::parse_malformed(vectors::MALFORMED).unwrap();
    assert!(cases.len() >= 40, "only {} cases", cases.len());
    for case in &cases {
        let e = match case.direction {
            Direction::Request => Request::decode(&case.raw).map(|_| ()),
            Direction::Device => DeviceLine::decode(&case.raw).map(|_| ()),
        }
        .expect_err(&case.title);
        assert_eq!(e.kind_name(), case.error, "{}", case.title);
        assert_eq!(e.field().map(str::to_string), case.field, "{}", case.title);
        assert_eq!(e.seq(), case.seq, "{}", case.title);
        if case.direction == Direction::Request {
            let reply = e.reply().map(|r| r.to_line().unwrap());
            assert_eq!(reply, case.reply, "{}", case.title);
            // Through the accumulator: overlong lines are cut there, the rest arrive whole.
            let mut acc = LineAccumulator::<MAX_REQUEST_LINE>::new();
            let mut input: Vec<u8> = case.raw.clone();
            input.push(b'\n');
            let mut input = &input[..];
            match acc.next_frame(&mut input) {
                Frame::Overlong => assert_eq!(case.error, "too_long", "{}", case.title),
                Frame::Line(l) => {
                    assert_eq!(l, case.raw.strip_suffix(b"\r").unwrap_or(&case.raw));
                    assert_eq!(Request::decode(l).unwrap_err(), e, "{}", case.title);
                }
                Frame::Incomplete => panic!("{}: no frame", case.title),
            }
        } else {
            assert_eq!(case.reply, None, "{}", case.title);
        }
    }
}

#[test]
fn vector_parser_reports_bad_files() {
    assert!(vectors::parse_exchanges("> 1 STAT *00\n").is_err());
    assert!(vectors::parse_exchanges("== t\n? x\n").is_err());
    assert!(vectors::parse_exchanges("== t\n~ a\n").is_err());
    let e = vectors::parse_malformed("== t\ndir: request\n").unwrap_err();
    assert_eq!(e.line, 1);
    assert_eq!(vectors::unescape("a\\x41\\\\\\r").unwrap(), b"aA\\\r");
    assert!(vectors::unescape("\\x4").is_err());
}

#[test]
fn protocol_md_examples_are_golden_lines() {
    let spec = include_str!("../PROTOCOL.md");
    let mut n = 0;
    for l in spec.lines() {
        let Some((tag, line)) = l.split_once(' ') else {
            continue;
        };
        if [">", "<", "!"].contains(&tag) && line.contains(" *") {
            n += 1;
            assert!(
                vectors::EXCHANGES.lines().any(|v| v == l)
                    || vectors::EXCHANGES_V2.lines().any(|v| v == l),
                "not in vectors: {l}"
            );
        }
    }
    assert!(n >= 40, "only {n} example lines");
    // The timing example of section 9: 0 -> -85 deg at 30 deg/s, 60 deg/s².
    let c = caps();
    assert_eq!(c.move_timeout_ms(Millideg(0), Millideg(-85_000)), 7668);
    assert!(spec.contains("the host waits 7.67 s"));
    // The checksum example of section 2.
    assert!(spec.contains("`btfrig rig crc \"4 HOME\"` prints\n`4 HOME *E1`"));
    assert_eq!(seal_line("4 HOME"), "4 HOME *E1");
    assert!(spec.contains("`btfrig rig crc --proto 2 \"4 HOME\"` prints `4 HOME *96BB`"));
    assert!(spec.contains("Example: `4 HOME *96BB`"));
    assert_eq!(seal_line_as("4 HOME", Checksum::Crc16), "4 HOME *96BB");
}

#[test]
fn a_seq_older_than_the_newest_acted_on_is_stale_and_wraps_correctly() {
    use crate::replay::seq_after;
    assert!(seq_after(5, 4) && !seq_after(4, 5) && !seq_after(4, 4));
    assert!(seq_after(1, 65535), "1 follows 65535");
    assert!(!seq_after(65535, 1));
    let mut cache = ReplayCache::new();
    let line = b"4235 TRIG 10 *00";
    assert_eq!(cache.lookup(4235, line), Lookup::New);
    assert!(cache.store(4235, line, b"4235 OK TRIG count=1 *00\n"));
    // "4235 TRIG" with its first bytes dropped reads as seq 5, 35 or 235: never acted on.
    for seq in [5, 35, 235, 4234] {
        assert_eq!(
            cache.lookup(seq, b"5 TRIG 10 *00"),
            Lookup::Stale,
            "seq {seq}"
        );
    }
    assert_eq!(cache.lookup(4236, b"4236 STAT *00"), Lookup::New);
    cache.clear();
    assert_eq!(
        cache.lookup(5, b"5 TRIG 10 *00"),
        Lookup::New,
        "HELLO starts afresh"
    );
}

// ---- corruption: what each checksum lets through ----

/// Corrupted lines tried and accepted (undetected), per kind of corruption.
#[derive(Debug, Default, Clone, Copy, PartialEq, Eq)]
struct Census {
    /// Every single bit flipped, one at a time.
    bits: (u64, u64),
    /// Every pair of bits flipped (any two positions of the line).
    bit_pairs: (u64, u64),
    /// Every byte replaced by every other value.
    bytes: (u64, u64),
    /// Every pair of adjacent bytes replaced by every other pair of line bytes (printable, CR,
    /// LF): with `bytes`, every 16-bit burst (a pair holding any other byte is refused for
    /// that byte alone, as `bytes` shows, before any checksum is looked at).
    byte_pairs: (u64, u64),
    /// Every two bytes of the line swapped (where they differ).
    swaps: (u64, u64),
}

/// Whether the receiver accepts any frame of `bytes` (split at LFs, as the accumulator does).
fn accepted(bytes: &[u8], device: bool, checksum: Checksum) -> bool {
    let decode = |l: &[u8]| {
        if device {
            DeviceLine::decode_as(l, checksum).is_ok()
        } else {
            Request::decode_in_session(l, checksum).is_ok()
        }
    };
    bytes.split(|&b| b == b'\n').any(decode)
}

/// Tries every corruption of `line` (a `device` line or a request) of each kind.
fn census(line: &[u8], device: bool, checksum: Checksum, c: &mut Census) {
    assert!(
        accepted(line, device, checksum),
        "{}",
        String::from_utf8_lossy(line)
    );
    let mut buf = line.to_vec();
    let tally = |slot: &mut (u64, u64), buf: &[u8]| {
        slot.0 += 1;
        if accepted(buf, device, checksum) {
            slot.1 += 1;
        }
    };
    let nbits = line.len() * 8;
    for i in 0..nbits {
        buf[i / 8] ^= 1 << (i % 8);
        tally(&mut c.bits, &buf);
        for j in i + 1..nbits {
            buf[j / 8] ^= 1 << (j % 8);
            tally(&mut c.bit_pairs, &buf);
            buf[j / 8] ^= 1 << (j % 8);
        }
        buf[i / 8] ^= 1 << (i % 8);
    }
    for i in 0..line.len() {
        for v in (0..=u8::MAX).filter(|&v| v != line[i]) {
            buf[i] = v;
            tally(&mut c.bytes, &buf);
        }
        buf[i] = line[i];
    }
    let line_bytes: Vec<u8> = (0x20..=0x7E).chain([b'\r', b'\n']).collect();
    for i in 0..line.len() - 1 {
        for &a in &line_bytes {
            for &b in &line_bytes {
                if [a, b] != [line[i], line[i + 1]] {
                    [buf[i], buf[i + 1]] = [a, b];
                    tally(&mut c.byte_pairs, &buf);
                }
            }
        }
        [buf[i], buf[i + 1]] = [line[i], line[i + 1]];
    }
    for i in 0..line.len() {
        for j in i + 1..line.len() {
            if line[i] != line[j] {
                buf.swap(i, j);
                tally(&mut c.swaps, &buf);
                buf.swap(i, j);
            }
        }
    }
}

/// The lines of the protocol-2 vectors sealed with CRC-16, one of each form (lines that differ
/// only in their seq count once): (line, is a device line).
fn crc16_vector_lines() -> Vec<(String, bool)> {
    let form = |l: &str| {
        l.split_once(' ')
            .map(|(_, rest)| rest.rsplit_once(" *").map(|(c, _)| c.to_string()))
    };
    let mut out: Vec<(String, bool)> = Vec::new();
    for ex in vectors::parse_exchanges(vectors::EXCHANGES_V2).unwrap() {
        for step in ex.steps {
            let (line, device) = match step {
                Step::Send(l) => (l, false),
                Step::Reply(l) | Step::Event(l) => (l, true),
                Step::Tolerate { .. } => continue,
            };
            let ok = if device {
                DeviceLine::decode_as(line.as_bytes(), Checksum::Crc16).is_ok()
            } else {
                Request::decode_as(line.as_bytes(), Checksum::Crc16).is_ok()
            };
            if ok && !out.iter().any(|(l, _)| form(l) == form(&line)) {
                out.push((line, device));
            }
        }
    }
    out
}

/// The same line sealed with `checksum` instead.
fn resealed(line: &str, checksum: Checksum) -> String {
    let (content, _) = line.rsplit_once(" *").unwrap();
    seal_line_as(content, checksum)
}

/// Every single-bit flip, every pair of bit flips, every byte replaced by any other value,
/// every 16-bit burst (two adjacent bytes replaced) and every swap of two bytes of every CRC-16
/// line of the protocol-2 vectors is detected. The same lines sealed with CRC-8 (protocol 1) let some bursts
/// and some pairs of flips through: that is why protocol 2 exists. With `BTFRIG_FIGURES` set to
/// a directory, the counts go to `crc.json` there (for docs/reliability.md).
#[test]
fn every_bit_flip_bit_pair_byte_pair_and_swap_is_detected_under_protocol_2() {
    let lines = crc16_vector_lines();
    assert!(lines.len() >= 20, "only {} distinct lines", lines.len());
    let (mut v2, mut v1) = (Census::default(), Census::default());
    for (line, device) in &lines {
        census(line.as_bytes(), *device, Checksum::Crc16, &mut v2);
        let old = resealed(line, Checksum::Crc8);
        census(old.as_bytes(), *device, Checksum::Crc8, &mut v1);
    }
    let passed = |c: &Census| {
        [
            c.bits.1,
            c.bit_pairs.1,
            c.bytes.1,
            c.byte_pairs.1,
            c.swaps.1,
        ]
    };
    assert_eq!(
        passed(&v2),
        [0; 5],
        "protocol 2 let corruptions through: {v2:?}"
    );
    assert_eq!(
        (v1.bits.1, v1.bytes.1),
        (0, 0),
        "CRC-8 catches every single-bit flip"
    );
    assert!(
        v1.byte_pairs.1 > 0,
        "CRC-8 passes some 16-bit bursts: {v1:?}"
    );
    assert!(
        v2.byte_pairs.0 > 5_000_000 && v2.bit_pairs.0 > 1_000_000,
        "{v2:?}"
    );
    if let Ok(dir) = std::env::var("BTFRIG_FIGURES") {
        let row = |c: &Census| {
            std::format!(
                "{{\"bits\": [{}, {}], \"bit_pairs\": [{}, {}], \"bytes\": [{}, {}], \"byte_pairs\": [{}, {}], \"swaps\": [{}, {}]}}",
                c.bits.0, c.bits.1, c.bit_pairs.0, c.bit_pairs.1, c.bytes.0, c.bytes.1,
                c.byte_pairs.0, c.byte_pairs.1, c.swaps.0, c.swaps.1
            )
        };
        let json = std::format!(
            "{{\"lines\": {}, \"crc16\": {}, \"crc8\": {}}}\n",
            lines.len(),
            row(&v2),
            row(&v1)
        );
        std::fs::create_dir_all(&dir).unwrap();
        std::fs::write(std::path::Path::new(&dir).join("crc.json"), json).unwrap();
    }
}

/// Random damage beyond what CRC-16 is guaranteed to catch (3 to 8 bytes of a line replaced by
/// random printable bytes): the share whose checksum still verifies is about 2^-16 under
/// protocol 2 and 2^-8 under protocol 1 (PROTOCOL.md §2); the strict syntax refuses most of
/// those again. Seeded, so the counts are fixed.
#[test]
fn random_heavy_damage_passes_crc16_about_once_in_65536() {
    const TRIALS: u64 = 300_000;
    let lines = crc16_vector_lines();
    // Per checksum: (checksum verified, line accepted).
    let mut passed = [(0u64, 0u64); 2];
    for (k, checksum) in [Checksum::Crc16, Checksum::Crc8].into_iter().enumerate() {
        let mut x: u64 = 0x2545_F491_4F6C_DD1D;
        let mut next = move || {
            x ^= x << 13;
            x ^= x >> 7;
            x ^= x << 17;
            x
        };
        for t in 0..TRIALS {
            let (line, device) = &lines[(t as usize) % lines.len()];
            let original = resealed(line, checksum).into_bytes();
            let mut buf = original.clone();
            let n = 3 + (next() % 6) as usize;
            for _ in 0..n {
                let i = (next() % buf.len() as u64) as usize;
                buf[i] = 0x20 + (next() % 95) as u8;
            }
            if buf == original {
                continue;
            }
            let result = if *device {
                DeviceLine::decode_as(&buf, checksum).map(|_| ())
            } else {
                Request::decode_in_session(&buf, checksum).map(|_| ())
            };
            let verified = match result {
                Ok(()) => {
                    passed[k].1 += 1;
                    true
                }
                Err(e) => e.error_code() != Some(ErrorCode::Checksum),
            };
            if verified {
                passed[k].0 += 1;
            }
        }
    }
    let [v2, v1] = passed;
    // At most TRIALS / 65536 ≈ 4.6 and TRIALS / 256 ≈ 1170 verified checksums (fewer: damage
    // that hits the checksum's own digits often leaves no valid hex, which is refused outright).
    assert!(
        v2.0 <= 20,
        "CRC-16 verified {} of {TRIALS} damaged lines",
        v2.0
    );
    assert!(
        (200..=1500).contains(&v1.0),
        "CRC-8 verified {} of {TRIALS}",
        v1.0
    );
    if let Ok(dir) = std::env::var("BTFRIG_FIGURES") {
        let json = std::format!(
            "{{\"trials\": {TRIALS}, \"crc16\": {{\"verified\": {}, \"accepted\": {}}}, \"crc8\": {{\"verified\": {}, \"accepted\": {}}}}}\n",
            v2.0, v2.1, v1.0, v1.1
        );
        std::fs::create_dir_all(&dir).unwrap();
        std::fs::write(std::path::Path::new(&dir).join("crc-random.json"), json).unwrap();
    }
}
