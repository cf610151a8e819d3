//! Links Embree 3 only when the `embree` feature is on, so a plain build needs no Embree.

fn main() {
    println!("cargo:rerun-if-env-changed=EMBREE_LIB_DIR");
    if std::env::var_os("CARGO_FEATURE_EMBREE").is_some() {
        if let Some(dir) = std::env::var_os("EMBREE_LIB_DIR") {
            println!("cargo:rustc-link-search=native={}", dir.to_string_lossy());
        }
        println!("cargo:rustc-link-lib=embree3");
    }
}
