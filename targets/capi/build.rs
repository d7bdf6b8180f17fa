//! Gives `libsemradiff.so` its soname on ELF targets, as cargo-c does:
//! `libsemradiff.so.0.0.P` for version 0.0.P, `libsemradiff.so.0.M` for
//! 0.M.x (before 1.0 every minor release may break the ABI) and
//! `libsemradiff.so.M` from 1.0 on. Without it the linker records a
//! program's dependency as plain `libsemradiff.so`, the development link
//! name, instead of the ABI it was built against. `install.sh` installs
//! the library under that name (targets/capi/README.md, "Install").

fn main() {
    println!("cargo:rerun-if-changed=build.rs");
    let var = |name: &str| std::env::var(name).unwrap_or_default();
    if !matches!(var("CARGO_CFG_TARGET_OS").as_str(), "linux" | "android" | "freebsd" | "netbsd" | "openbsd") {
        return;
    }
    let (major, minor, patch) =
        (var("CARGO_PKG_VERSION_MAJOR"), var("CARGO_PKG_VERSION_MINOR"), var("CARGO_PKG_VERSION_PATCH"));
    let sover = match (major.as_str(), minor.as_str()) {
        ("0", "0") => format!("0.0.{patch}"),
        ("0", _) => format!("0.{minor}"),
        _ => major,
    };
    println!("cargo:rustc-cdylib-link-arg=-Wl,-soname,libsemradiff.so.{sover}");
}
