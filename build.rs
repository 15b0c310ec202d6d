//! Gives every cathnav binary (and test binary) an rpath to the libtorch that
//! torch-sys linked against, so it runs without LD_LIBRARY_PATH.
fn main() {
    println!("cargo:rerun-if-env-changed=DEP_TCH_LIBTORCH_LIB");
    if let Ok(dir) = std::env::var("DEP_TCH_LIBTORCH_LIB") {
        println!("cargo:rustc-link-arg=-Wl,-rpath,{dir}");
        println!("cargo:rustc-env=CATHNAV_LIBTORCH_LIB={dir}");
    }
}
