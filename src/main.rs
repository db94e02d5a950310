fn main() -> std::process::ExitCode {
    magcal::cli::main()
}
