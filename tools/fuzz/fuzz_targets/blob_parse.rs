//! Fuzzes the blob reader: any byte string must parse or be refused with a
//! typed error, never panic; every view of an accepted blob must be readable.
//! Each input is tried as is and with its CRC-32 field recomputed, so that
//! mutations reach the table and payload checks behind the checksum.
#![no_main]

use libfuzzer_sys::fuzz_target;
use semradiff_quant::blob::{AlignedBytes, Blob};
use semradiff_quant::crc32::crc32;

/// Address range of a slice's bytes.
fn span<T>(s: &[T]) -> (usize, usize) {
    let a = s.as_ptr() as usize;
    (a, a + core::mem::size_of_val(s))
}

/// True when the ranges share no byte (empty ranges share none).
fn disjoint(a: (usize, usize), b: (usize, usize)) -> bool {
    a.0 == a.1 || b.0 == b.1 || a.1 <= b.0 || b.1 <= a.0
}

fn check(bytes: &[u8]) {
    let file = AlignedBytes::new(bytes);
    if let Ok(blob) = Blob::parse(file.as_bytes()) {
        let _ = blob.config();
        let mut spans = Vec::new();
        for t in blob.tensors() {
            assert_eq!(t.data.len(), t.numel() * t.dtype.size());
            let _ = (t.as_f32(), t.as_f16_bits(), t.as_i8(), t.as_i32(), t.scales());
            assert!(blob.tensor(t.name).is_some());
            spans.push([span(t.data), t.scales().map_or((0, 0), span)]);
        }
        // No accepted blob lets one tensor alias another (or its own scales).
        for (i, a) in spans.iter().enumerate() {
            assert!(disjoint(a[0], a[1]));
            for b in &spans[..i] {
                assert!(a.iter().all(|&x| b.iter().all(|&y| disjoint(x, y))));
            }
        }
    }
}

fuzz_target!(|data: &[u8]| {
    check(data);
    if data.len() >= 52 {
        let mut fixed = data.to_vec();
        fixed[48..52].fill(0);
        let c = crc32(&fixed);
        fixed[48..52].copy_from_slice(&c.to_le_bytes());
        check(&fixed);
    }
});
