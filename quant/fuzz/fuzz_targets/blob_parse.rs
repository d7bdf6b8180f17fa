//! Fuzzes the blob reader: any byte string must parse or be refused with a
//! typed error, never panic; every view of an accepted blob must be readable.
#![no_main]

use libfuzzer_sys::fuzz_target;
use semradiff_quant::blob::{AlignedBytes, Blob};

fuzz_target!(|data: &[u8]| {
    let file = AlignedBytes::new(data);
    if let Ok(blob) = Blob::parse(file.as_bytes()) {
        let _ = blob.config();
        for t in blob.tensors() {
            assert_eq!(t.data.len(), t.numel() * t.dtype.size());
            let _ = (t.as_f32(), t.as_f16_bits(), t.as_i8(), t.as_i32(), t.scales());
            assert!(blob.tensor(t.name).is_some());
        }
    }
});
