fn main() -> std::process::ExitCode {
    cathnav::cli::main()
}
