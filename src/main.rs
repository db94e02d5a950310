fn main() {
    println!("magcal: work in progress");
}
