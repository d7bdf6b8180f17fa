//! Fuzzes the blob reader: any byte string must parse or be refused with a
//! typed error, never panic; every view of an accepted blob must be readable.
//! Each input is tried as is and with its CRC-32 field recomputed, so that
//! mutations reach the table and payload checks behind the checksum.
#![no_main]

use libfuzzer_sys::fuzz_target;
use semradiff_quant::blob::{AlignedBytes, Blob};
use semradiff_quant::crc32::crc32;

fn check(bytes: &[u8]) {
    let file = AlignedBytes::new(bytes);
    if let Ok(blob) = Blob::parse(file.as_bytes()) {
        let _ = blob.config();
        for t in blob.tensors() {
            assert_eq!(t.data.len(), t.numel() * t.dtype.size());
            let _ = (t.as_f32(), t.as_f16_bits(), t.as_i8(), t.as_i32(), t.scales());
            assert!(blob.tensor(t.name).is_some());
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
