//! The TM framing: the manual's example packets byte for byte, and property tests — encode then
//! decode is the identity, any split of a byte stream into reads gives the same packets, a
//! flipped byte is an error (never a different packet), and the decoder recovers after garbage.

use grl_robot_bridge::codec::{CodecError, Decoder, Header, Packet, checksum, decode_all};
use proptest::prelude::*;

/// Request → reply pairs and replies from Techman's manual and drivers (checksums recomputed).
const MANUAL: &[&str] = &[
    "$TMSCT,25,1,ChangeBase(\"RobotBase\"),*08",
    "$TMSCT,4,1,OK,*5C",
    "$CPERR,2,02,*4A",
    "$TMSTA,2,00,*41",
    "$TMSTA,15,00,true,Listen1,*79",
    "$TMSTA,9,00,false,,*37",
    "$TMSTA,5,01,15,*6F",
    "$TMSTA,10,01,15,none,*7D",
    "$TMSCT,15,99,ScriptExit(),*57",
    "$TMSCT,5,99,OK,*6C",
    "$TMSCT,8,2,OK;2;3,*52",
    "$TMSCT,9,4,ERROR;1,*02",
    "$TMSVR,10,T9,0,00,OK,*16",
    "$TMSVR,26,SVRpy0,12,Coord_Robot_Tool,*22",
    "$TMSVR,56,SVRpy0,12,Coord_Robot_Tool={417.5,-122.3,343.9,180,0,90},*39",
    "$TMSCT,9,0,Listen1,*4C",
    "$TMSTA,10,01,01,true,*64",
    "$CPERR,2,F1,*3F",
];

fn one(text: &str) -> Result<Packet, CodecError> {
    let mut all = decode_all(format!("{text}\r\n").as_bytes());
    assert_eq!(all.len(), 1, "{text}: {all:?}");
    all.remove(0)
}

#[test]
fn the_manuals_packets_decode_and_encode_byte_for_byte() {
    for text in MANUAL {
        let p = one(text).unwrap_or_else(|e| panic!("{text}: {e}"));
        assert_eq!(p.encode(), format!("{text}\r\n").into_bytes(), "{text}");
        assert_eq!(p.to_string(), *text);
    }
    let p = one("$TMSCT,25,1,ChangeBase(\"RobotBase\"),*08").unwrap();
    assert_eq!(p, Packet::new(Header::Tmsct, "1,ChangeBase(\"RobotBase\")"));
    // DATA may end in a comma: LEN delimits it.
    assert_eq!(one("$TMSTA,9,00,false,,*37").unwrap().data, "00,false,");
}

#[test]
fn lower_case_checksums_are_accepted_and_upper_case_written() {
    let p = one("$TMSCT,4,1,OK,*5c").unwrap();
    assert_eq!(p.to_string(), "$TMSCT,4,1,OK,*5C");
}

#[test]
fn bad_packets_are_typed_errors_with_their_cperr_code() {
    let e = one("$TMSCT,25,1,ChangeBase(\"RobotBase\"),*09").unwrap_err();
    assert_eq!(e, CodecError::Checksum { expected: 0x08, got: 0x09 });
    assert_eq!(e.cperr(), "02");
    // A header the controller does not know (with a correct checksum): 03.
    let body = "TMXXX,2,00,";
    let e = one(&format!("${body}*{:02X}", checksum(body.as_bytes()))).unwrap_err();
    assert_eq!(e, CodecError::UnknownHeader("TMXXX".into()));
    assert_eq!(e.cperr(), "03");
    // A length that does not match the DATA: 01.
    let e = one("$TMSCT,5,1,OK,*5C").unwrap_err();
    assert!(matches!(e, CodecError::Framing(_)), "{e:?}");
    assert_eq!(e.cperr(), "01");
    // A length that is not a number, or too many digits, or over the limit.
    assert!(matches!(one("$TMSCT,x,1,OK,*5C").unwrap_err(), CodecError::Framing(_)));
    assert!(matches!(one("$TMSCT,123456789,1,OK,*5C").unwrap_err(), CodecError::Framing(_)));
    let mut d = Decoder::new(16);
    d.push(b"$TMSCT,17,12345678901234567,*00\r\n");
    assert_eq!(d.next_packet(), Some(Err(CodecError::TooLong { len: 17, max: 16 })));
    // Not UTF-8: 04.
    let mut raw = b"$TMSCT,2,\xff\xfe,".to_vec();
    let cs = checksum(&raw[1..]);
    raw.extend_from_slice(format!("*{cs:02X}\r\n").as_bytes());
    let all = decode_all(&raw);
    assert_eq!(all, vec![Err(CodecError::NotUtf8)]);
}

#[test]
fn the_decoder_recovers_after_garbage_and_bad_packets() {
    let stream = b"garbage$TMSCT,4,1,OK,*00\r\n$$TMSTA,2,00,*41\r\nnoise$TMSCT,5,99,OK,*6C\r\n";
    let all = decode_all(stream);
    let ok: Vec<String> = all.iter().filter_map(|r| r.as_ref().ok().map(ToString::to_string)).collect();
    assert_eq!(ok, vec!["$TMSTA,2,00,*41".to_string(), "$TMSCT,5,99,OK,*6C".into()]);
    assert!(all.iter().any(|r| matches!(r, Err(CodecError::Checksum { .. }))));
}

#[test]
fn the_buffer_is_bounded() {
    let mut d = Decoder::new(64);
    // A stream of bytes without '$' is dropped at once.
    for _ in 0..1000 {
        d.push(&[b'x'; 1024]);
    }
    assert_eq!(d.buffered(), 0);
    // A packet that never ends: the length bound turns it into an error, not a growing buffer.
    d.push(b"$TMSCT,99999,");
    assert!(matches!(d.next_packet(), Some(Err(CodecError::TooLong { .. }))));
    assert_eq!(d.next_packet(), None);
    assert_eq!(d.buffered(), 0);
}

fn header() -> impl Strategy<Value = Header> {
    prop::sample::select(Header::ALL.to_vec())
}

/// DATA: any text, commas, semicolons, quotes, line breaks and `$`/`*` included.
fn data() -> impl Strategy<Value = String> {
    prop::collection::vec(
        prop_oneof![
            4 => any::<char>(),
            1 => prop::sample::select(vec![',', ';', '*', '$', '\r', '\n', '"', '(', ')']),
        ],
        0..120,
    )
    .prop_map(|c| c.into_iter().collect())
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(256))]

    #[test]
    fn encode_then_decode_is_the_identity(h in header(), d in data()) {
        let p = Packet::new(h, d);
        let all = decode_all(&p.encode());
        prop_assert_eq!(all, vec![Ok(p)]);
    }

    #[test]
    fn any_split_into_reads_gives_the_same_packets(
        packets in prop::collection::vec((header(), data()), 1..6),
        cuts in prop::collection::vec(any::<prop::sample::Index>(), 0..12),
    ) {
        let packets: Vec<Packet> = packets.into_iter().map(|(h, d)| Packet::new(h, d)).collect();
        let stream: Vec<u8> = packets.iter().flat_map(Packet::encode).collect();
        let mut points: Vec<usize> = cuts.iter().map(|i| i.index(stream.len() + 1)).collect();
        points.push(0);
        points.push(stream.len());
        points.sort_unstable();
        let mut d = Decoder::default();
        let mut out = Vec::new();
        for w in points.windows(2) {
            d.push(&stream[w[0]..w[1]]);
            while let Some(r) = d.next_packet() {
                out.push(r.unwrap());
            }
        }
        prop_assert_eq!(out, packets);
        prop_assert_eq!(d.buffered(), 0);
    }

    #[test]
    fn a_flipped_byte_never_yields_another_packet(h in header(), d in data(), at in any::<prop::sample::Index>(), bit in 0u8..8) {
        let p = Packet::new(h, d);
        let mut bytes = p.encode();
        let i = at.index(bytes.len());
        bytes[i] ^= 1 << bit;
        // Whatever the decoder makes of it, it never returns a packet that differs from the
        // original and checks out (a one-bit change always changes the XOR checksum).
        for q in decode_all(&bytes).into_iter().flatten() {
            prop_assert!(q == p, "a corrupted stream gave {:?}", q);
        }
    }
}
