fn main() {
    std::process::exit(afro::run(std::env::args().collect()));
}
