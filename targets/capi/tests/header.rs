//! The committed header is what cbindgen makes from the source now.
//! `SEMRADIFF_BLESS=1 cargo test -p semradiff-capi --test header` rewrites it.

use std::path::Path;

#[test]
fn the_committed_header_is_generated_from_the_source() {
    let crate_dir = Path::new(env!("CARGO_MANIFEST_DIR"));
    let config = cbindgen::Config::from_file(crate_dir.join("cbindgen.toml")).expect("cbindgen.toml");
    let mut generated = Vec::new();
    cbindgen::Builder::new()
        .with_crate(crate_dir)
        .with_config(config)
        .generate()
        .expect("cbindgen generates the header")
        .write(&mut generated);
    let generated = String::from_utf8(generated).expect("UTF-8 header");
    let path = crate_dir.join("include/semradiff.h");
    if std::env::var_os("SEMRADIFF_BLESS").is_some() {
        std::fs::write(&path, &generated).expect("write include/semradiff.h");
        return;
    }
    let committed = std::fs::read_to_string(&path).unwrap_or_default();
    if committed != generated {
        let line = committed.lines().zip(generated.lines()).position(|(a, b)| a != b);
        let first = match line {
            Some(i) => format!(
                "first difference at line {}:\n  committed: {}\n  generated: {}",
                i + 1,
                committed.lines().nth(i).unwrap_or(""),
                generated.lines().nth(i).unwrap_or("")
            ),
            None => format!("lengths differ: {} vs {} lines", committed.lines().count(), generated.lines().count()),
        };
        panic!(
            "targets/capi/include/semradiff.h is not what cbindgen makes from the source ({first}).\n\
             Regenerate it: SEMRADIFF_BLESS=1 cargo test -p semradiff-capi --test header"
        );
    }
}
