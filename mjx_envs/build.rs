// Records the interpreter PyO3 links against (the embedded binary builds its venv from it) and sets the
// rpath to its libpython so test binaries and the CLI start without LD_LIBRARY_PATH.
fn main() {
    let cfg = pyo3_build_config::get();
    if let Some(exe) = cfg.executable() {
        println!("cargo:rustc-env=AFRO_BUILD_PYTHON={exe}");
    }
    println!("cargo:rustc-env=AFRO_BUILD_PYTHON_VERSION={}.{}", cfg.version().major, cfg.version().minor);
    println!("cargo:rerun-if-env-changed=PYO3_PYTHON");
    pyo3_build_config::add_libpython_rpath_link_args();
}
