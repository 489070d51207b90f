fn main() {
    for p in std::env::args().skip(1) {
        let b = std::fs::read(&p).unwrap();
        match great_weights::read_pth(&b) {
            Ok(c) => println!("{p}: OK {} tensors, container {}, skipped {:?}: {:?}", c.tensors.len(), c.container, c.skipped, c.tensors.iter().map(|t| (&t.key, t.dtype.name(), &t.shape)).collect::<Vec<_>>()),
            Err(e) => println!("{p}: ERR {e}"),
        }
    }
}
