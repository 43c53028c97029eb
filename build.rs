// Sets the rpath to the libpython PyO3 links against, so the `afro` binary starts without LD_LIBRARY_PATH.
fn main() {
    pyo3_build_config::add_libpython_rpath_link_args();
}
