//! Blob round trips and every class of bad input (compiled only for tests:
//! `mod tests` is declared under `#[cfg(test)]` in blob/mod.rs).

#[cfg(test)]
use super::*;
use crate::crc32::crc32;
use proptest::prelude::*;

fn sample() -> std::vec::Vec<u8> {
    let mut w = BlobWriter::new(r#"{"preset":"tiny"}"#);
    w.add_f32("a.weight", &[2, 3], &[1.0, -2.0, 3.5, 0.0, 1e-3, 7.0]).unwrap();
    w.add_f16_bits("b.weight", &[4], &[0x3c00, 0xc000, 0x0000, 0x7bff]).unwrap();
    w.add_i8("c.weight", &[2, 2, 1], &[-127, 5, 0, 127], &[0.5, 0.25]).unwrap();
    w.add_i32("d.index", &[3], &[-1, 0, 65536]).unwrap();
    w.add_f32("scalar", &[], &[42.0]).unwrap();
    w.finish()
}

fn recrc(bytes: &mut [u8]) {
    bytes[CRC_OFFSET..CRC_OFFSET + 4].fill(0);
    let c = crc32(bytes);
    bytes[CRC_OFFSET..CRC_OFFSET + 4].copy_from_slice(&c.to_le_bytes());
}

#[test]
fn round_trip_is_zero_copy_and_exact() {
    let file = AlignedBytes::new(&sample());
    let blob = Blob::parse(file.as_bytes()).unwrap();
    assert_eq!(blob.config(), r#"{"preset":"tiny"}"#);
    assert_eq!(blob.len(), 5);
    let a = blob.tensor("a.weight").unwrap();
    assert_eq!(a.shape(), &[2, 3]);
    assert_eq!(a.as_f32().unwrap(), &[1.0, -2.0, 3.5, 0.0, 1e-3, 7.0]);
    assert_eq!(a.data.as_ptr() as usize % 64, 0);
    assert_eq!(blob.tensor("b.weight").unwrap().as_f16_bits().unwrap(), &[0x3c00, 0xc000, 0, 0x7bff]);
    let c = blob.tensor("c.weight").unwrap();
    assert_eq!((c.as_i8().unwrap(), c.scales().unwrap()), (&[-127i8, 5, 0, 127][..], &[0.5f32, 0.25][..]));
    assert_eq!(blob.tensor("d.index").unwrap().as_i32().unwrap(), &[-1, 0, 65536]);
    let s = blob.tensor("scalar").unwrap();
    assert_eq!((s.shape().len(), s.numel(), s.as_f32().unwrap()), (0, 1, &[42.0f32][..]));
    assert!(blob.tensor("missing").is_none());
    let names: std::vec::Vec<&str> = blob.tensors().map(|t| t.name).collect();
    assert_eq!(names, ["a.weight", "b.weight", "c.weight", "d.index", "scalar"]);
    assert_eq!(blob.expect_config(r#"{"preset":"tiny"}"#), Ok(()));
    assert_eq!(blob.expect_config(r#"{"preset":"ours-m"}"#), Err(BlobError::WrongConfig));
}

#[test]
fn every_truncation_is_an_error() {
    let bytes = sample();
    for len in 0..bytes.len() {
        let file = AlignedBytes::new(&bytes[..len]);
        assert!(Blob::parse(file.as_bytes()).is_err(), "truncated to {len} bytes was accepted");
    }
}

#[test]
fn every_flipped_byte_is_detected() {
    let bytes = sample();
    for i in 0..bytes.len() {
        let mut b = bytes.clone();
        b[i] ^= 0x5a;
        let file = AlignedBytes::new(&b);
        assert!(Blob::parse(file.as_bytes()).is_err(), "corruption at byte {i} was accepted");
    }
    let mut b = bytes.clone();
    let last = b.len() - 1;
    b[last] ^= 1;
    let file = AlignedBytes::new(&b);
    assert!(matches!(Blob::parse(file.as_bytes()), Err(BlobError::Corrupt { .. })));
}

#[test]
fn header_errors_are_typed() {
    let bytes = sample();
    let parse = |b: &[u8]| Blob::parse(AlignedBytes::new(b).as_bytes()).map(|_| ());
    let mut b = bytes.clone();
    b[0] = b'X';
    assert_eq!(parse(&b), Err(BlobError::BadMagic));
    let mut b = bytes.clone();
    b[8..12].copy_from_slice(&2u32.to_le_bytes());
    recrc(&mut b);
    assert_eq!(parse(&b), Err(BlobError::UnsupportedVersion { found: 2 }));
    let mut b = bytes.clone();
    b[12..16].copy_from_slice(&ENDIAN_MARK.to_be_bytes());
    recrc(&mut b);
    assert_eq!(parse(&b), Err(BlobError::WrongEndianness));
    assert!(matches!(parse(&bytes[..10]), Err(BlobError::Truncated { what: "header", .. })));
    // A bad dtype code with a valid checksum is a field error naming the tensor.
    let mut b = bytes.clone();
    let table = 64 + r#"{"preset":"tiny"}"#.len().div_ceil(8) * 8;
    b[table + 2] = 9;
    recrc(&mut b);
    assert_eq!(parse(&b), Err(BlobError::BadField { field: "dtype", tensor: Some(0) }));
    // A huge table count is refused before the (quadratic) name check.
    let mut b = bytes.clone();
    b[20..24].copy_from_slice(&(MAX_TENSORS + 1).to_le_bytes());
    recrc(&mut b);
    assert_eq!(parse(&b), Err(BlobError::BadField { field: "tensor_count", tensor: None }));
}

#[test]
fn non_zero_padding_is_refused() {
    // Config "{}" ends at 66 (padded to 72); entry "abc" ends at 72 + 64 + 3
    // (padded to 144 = header_bytes); the payload starts at 192.
    let mut w = BlobWriter::new("{}");
    w.add_f32("abc", &[1], &[1.0]).unwrap();
    let bytes = w.finish();
    assert_eq!(u32::from_le_bytes(bytes[16..20].try_into().unwrap()), 144);
    assert_eq!(u64::from_le_bytes(bytes[24..32].try_into().unwrap()), 192);
    assert!(Blob::parse(AlignedBytes::new(&bytes).as_bytes()).is_ok());
    for i in [66, 71, 139, 143, 144, 191] {
        let mut b = bytes.clone();
        b[i] = 1;
        recrc(&mut b);
        let r = Blob::parse(AlignedBytes::new(&b).as_bytes()).map(|_| ());
        assert!(matches!(r, Err(BlobError::BadField { field: "padding", .. })), "byte {i}: {r:?}");
    }
}

#[test]
fn the_writer_stops_at_max_tensors() {
    let mut w = BlobWriter::new("{}");
    for i in 0..MAX_TENSORS {
        w.add_f32(&std::format!("t{i}"), &[], &[0.0]).unwrap();
    }
    let r = w.add_f32("one.more", &[], &[0.0]);
    assert_eq!(r, Err(BlobError::BadField { field: "tensor_count", tensor: Some(MAX_TENSORS) }));
    let b = AlignedBytes::new(&w.finish());
    assert_eq!(Blob::parse(b.as_bytes()).unwrap().len(), MAX_TENSORS as usize);
}

#[test]
fn duplicate_names_and_misalignment() {
    let mut w = BlobWriter::new("{}");
    w.add_f32("x", &[1], &[1.0]).unwrap();
    assert_eq!(w.add_f32("x", &[1], &[2.0]), Err(BlobError::DuplicateName { tensor: 1 }));
    w.add_f32("y", &[1], &[2.0]).unwrap();
    let mut b = w.finish();
    // Rename "y" to "x" behind the writer's back.
    let pos = b.iter().rposition(|&c| c == b'y').unwrap();
    b[pos] = b'x';
    recrc(&mut b);
    let file = AlignedBytes::new(&b);
    assert_eq!(Blob::parse(file.as_bytes()).map(|_| ()), Err(BlobError::DuplicateName { tensor: 1 }));
    // Misaligned in memory.
    let good = w.finish();
    let mut shifted = std::vec![0u8; good.len() + 1];
    shifted[1..].copy_from_slice(&good);
    let file = AlignedBytes::new(&shifted);
    assert_eq!(Blob::parse(&file.as_bytes()[1..]).map(|_| ()), Err(BlobError::Misaligned));
}

#[test]
fn writer_rejects_bad_tensors() {
    let mut w = BlobWriter::new("{}");
    assert!(w.add_f32("", &[1], &[1.0]).is_err());
    assert!(w.add_f32("a", &[2], &[1.0]).is_err());
    assert!(w.add_f32("a", &[1; 7], &[1.0]).is_err());
    assert!(w.add_i8("q", &[2], &[1, 2], &[1.0]).is_err());
    assert!(w.add_i8("q", &[2], &[1, 2], &[1.0, f32::NAN]).is_err());
    assert!(w.add_i8("q", &[2], &[1, 2], &[1.0, 0.0]).is_err());
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(2000))]
    #[test]
    fn random_bytes_never_panic(bytes in proptest::collection::vec(any::<u8>(), 0..600)) {
        let file = AlignedBytes::new(&bytes);
        let _ = Blob::parse(file.as_bytes());
    }

    #[test]
    fn mutated_blobs_never_panic(edits in proptest::collection::vec((0usize..4096, any::<u8>()), 1..8), fix_crc: bool) {
        let mut b = sample();
        for (at, v) in edits {
            let n = b.len();
            b[at % n] = v;
        }
        if fix_crc {
            recrc(&mut b);
        }
        let file = AlignedBytes::new(&b);
        if let Ok(blob) = Blob::parse(file.as_bytes()) {
            for t in blob.tensors() {
                let _ = (t.as_f32(), t.as_i8(), t.scales(), t.numel());
            }
        }
    }
}

/// `quant/fuzz/seeds/small.srb` was written by `quant/fuzz/make_seed.py`
/// from docs/blob-format.md alone: the page is enough for a second
/// implementation, and this reader accepts what it wrote.
#[test]
fn a_blob_written_from_the_format_page_in_python_parses() {
    let file = AlignedBytes::new(include_bytes!("../../fuzz/seeds/small.srb"));
    let b = Blob::parse(file.as_bytes()).unwrap();
    assert_eq!(b.config(), r#"{"seed": true}"#);
    assert_eq!(b.len(), 3);
    let a = b.tensor("a.weight").unwrap();
    assert_eq!(a.shape(), &[2, 3]);
    assert_eq!(a.as_f32().unwrap(), &[1.0, -2.0, 0.5, 3.25, -0.125, 8.0]);
    let h = b.tensor("b.weight").unwrap().as_f16_bits().unwrap().to_vec();
    assert_eq!(h, [0x3C00, 0xBE00, 0x3400, 0x7BFF]);
    let c = b.tensor("c.weight").unwrap();
    assert_eq!(c.as_i8().unwrap(), &[1, -127, 127, 0, 5, -5]);
    assert_eq!(c.scales().unwrap(), &[0.5, 0.25]);
    // And the Rust writer produces the same bytes for the same content.
    let mut w = BlobWriter::new(r#"{"seed": true}"#);
    w.add_f32("a.weight", &[2, 3], &[1.0, -2.0, 0.5, 3.25, -0.125, 8.0]).unwrap();
    w.add_f16_bits("b.weight", &[4], &h).unwrap();
    w.add_i8("c.weight", &[2, 3], &[1, -127, 127, 0, 5, -5], &[0.5, 0.25]).unwrap();
    assert_eq!(w.finish(), include_bytes!("../../fuzz/seeds/small.srb").to_vec());
}

/// Byte offset of table entry `i` in `b` (walks the table as the format page says).
fn entry_at(b: &[u8], i: usize) -> usize {
    let config = u32::from_le_bytes(b[40..44].try_into().unwrap()) as usize;
    let mut at = (HEADER_BYTES + config).next_multiple_of(8);
    for _ in 0..i {
        let name = u16::from_le_bytes([b[at], b[at + 1]]) as usize;
        at = (at + ENTRY_BYTES + name).next_multiple_of(8);
    }
    at
}

/// Sets a u64 field of entry `i` (8: data_offset, 24: scale_offset) and recomputes the CRC.
fn patch_entry(b: &[u8], i: usize, field: usize, value: u64) -> std::vec::Vec<u8> {
    let mut b = b.to_vec();
    let at = entry_at(&b, i) + field;
    b[at..at + 8].copy_from_slice(&value.to_le_bytes());
    recrc(&mut b);
    b
}

fn field_u64(b: &[u8], i: usize, field: usize) -> u64 {
    let at = entry_at(b, i) + field;
    u64::from_le_bytes(b[at..at + 8].try_into().unwrap())
}

#[test]
fn tensors_sharing_payload_bytes_are_refused() {
    let parse = |b: &[u8]| Blob::parse(AlignedBytes::new(b).as_bytes()).map(|_| ());
    let mut w = BlobWriter::new("{}");
    w.add_f32("big", &[32], &[1.0; 32]).unwrap(); // 128 bytes: payload [0, 128)
    w.add_f32("twin", &[32], &[2.0; 32]).unwrap(); // [128, 256)
    w.add_f32("small", &[16], &[3.0; 16]).unwrap(); // [256, 320)
    w.add_i8("q", &[2, 4], &[1, 2, 3, 4, 5, 6, 7, 8], &[0.5, 0.25]).unwrap(); // data [320, 328), scales [384, 392)
    let b = w.finish();
    assert_eq!(parse(&b), Ok(()));
    assert_eq!(field_u64(&b, 1, 8), 128, "the layout this test patches");
    // The same bytes (CRC recomputed, so only the new check can refuse it).
    assert_eq!(parse(&patch_entry(&b, 1, 8, 0)), Err(BlobError::Overlap { tensor: 1, other: 0 }));
    // Partly: the second half of `big`, and a later tensor into an earlier one.
    assert_eq!(parse(&patch_entry(&b, 2, 8, 64)), Err(BlobError::Overlap { tensor: 2, other: 0 }));
    assert_eq!(parse(&patch_entry(&b, 0, 8, 192)), Err(BlobError::Overlap { tensor: 1, other: 0 }));
    // Data onto another tensor's scales, and scales onto another tensor's data
    // (`twin` holds 2.0, a valid scale).
    assert_eq!(parse(&patch_entry(&b, 2, 8, 384)), Err(BlobError::Overlap { tensor: 3, other: 2 }));
    assert_eq!(parse(&patch_entry(&b, 3, 24, 128)), Err(BlobError::Overlap { tensor: 3, other: 1 }));
}

#[test]
fn an_int8_tensor_whose_scales_are_its_data_is_refused() {
    let parse = |b: &[u8]| Blob::parse(AlignedBytes::new(b).as_bytes()).map(|_| ());
    let mut w = BlobWriter::new("{}");
    // The data bytes 00 00 80 3f read as f32 are 1.0, a valid scale.
    w.add_i8("q", &[1, 4], &[0, 0, -128, 63], &[0.5]).unwrap();
    let b = w.finish();
    assert_eq!(parse(&b), Ok(()));
    let data = field_u64(&b, 0, 8);
    assert_eq!(parse(&patch_entry(&b, 0, 24, data)), Err(BlobError::Overlap { tensor: 0, other: 0 }));
}

#[test]
fn empty_tensors_share_no_bytes() {
    // Zero-element tensors have empty ranges: the writer places them at the
    // next tensor's offset, and the reader accepts that.
    let mut w = BlobWriter::new("{}");
    w.add_f32("empty", &[0, 3], &[]).unwrap();
    w.add_f32("a", &[2], &[1.0, 2.0]).unwrap();
    w.add_f32("also.empty", &[0], &[]).unwrap();
    let b = w.finish();
    assert_eq!(field_u64(&b, 0, 8), field_u64(&b, 1, 8));
    let file = AlignedBytes::new(&b);
    assert_eq!(Blob::parse(file.as_bytes()).unwrap().len(), 3);
}
