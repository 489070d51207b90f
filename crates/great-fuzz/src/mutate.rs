//! The mutations: byte-level edits that reach the corners readers get wrong (length fields,
//! truncations, numbers in text headers), and splices of two inputs.

/// xorshift64*: small, fast, seeded (runs are reproducible from the seed).
#[derive(Debug, Clone)]
pub struct Rng(u64);

impl Rng {
    pub fn new(seed: u64) -> Self {
        Self(seed | 1)
    }

    pub fn next_u64(&mut self) -> u64 {
        self.0 ^= self.0 >> 12;
        self.0 ^= self.0 << 25;
        self.0 ^= self.0 >> 27;
        self.0.wrapping_mul(0x2545_F491_4F6C_DD1D)
    }

    /// Uniform in `0..n` (`n` > 0; 0 gives 0).
    pub fn below(&mut self, n: usize) -> usize {
        if n == 0 {
            0
        } else {
            (self.next_u64() % n as u64) as usize
        }
    }
}

/// Values that break length and count fields.
const INTERESTING: [u64; 16] = [
    0,
    1,
    2,
    0x7f,
    0x80,
    0xff,
    0x7fff,
    0xffff,
    0x7fff_ffff,
    0x8000_0000,
    0xffff_ffff,
    1 << 32,
    1 << 40,
    1 << 60,
    i64::MAX as u64,
    u64::MAX,
];

/// Numbers to put in place of a digit run of a text header.
const NUMBERS: [&str; 10] = [
    "0",
    "-1",
    "1",
    "65536",
    "4294967296",
    "18446744073709551615",
    "18446744073709551616",
    "99999999999999999999999",
    "1e308",
    "nan",
];

/// Applies 1 to 4 random mutations to `data` (`other` is a second corpus input for
/// splices); the result is at most `max_len` bytes.
pub fn mutate(data: &mut Vec<u8>, other: &[u8], rng: &mut Rng, max_len: usize) {
    let n = 1 + rng.below(4);
    for _ in 0..n {
        one(data, other, rng);
    }
    data.truncate(max_len);
}

fn one(d: &mut Vec<u8>, other: &[u8], rng: &mut Rng) {
    let len = d.len();
    match rng.below(12) {
        // flip 1..8 bits
        0 | 1 if len > 0 => {
            for _ in 0..1 + rng.below(8) {
                let i = rng.below(len);
                d[i] ^= 1 << rng.below(8);
            }
        }
        // an interesting or random byte
        2 if len > 0 => {
            let i = rng.below(len);
            d[i] = match rng.below(3) {
                0 => INTERESTING[rng.below(6)] as u8,
                _ => rng.next_u64() as u8,
            };
        }
        // a length field: 2, 4 or 8 bytes, either byte order, interesting or near the
        // input's own length
        3 | 4 if len >= 2 => {
            let w = [2usize, 4, 8][rng.below(3)].min(len);
            let i = rng.below(len - w + 1);
            let v = match rng.below(3) {
                0 => (len as u64)
                    .wrapping_add(rng.below(17) as u64)
                    .wrapping_sub(8),
                _ => INTERESTING[rng.below(INTERESTING.len())],
            };
            let b = if rng.below(4) == 0 {
                v.to_be_bytes()
            } else {
                v.to_le_bytes()
            };
            if rng.below(4) == 0 {
                d[i..i + w].copy_from_slice(&b[8 - w..]);
            } else {
                d[i..i + w].copy_from_slice(&b[..w]);
            }
        }
        // a number in a text header
        5 if len > 0 => {
            let start = rng.below(len);
            if let Some(p) = d[start..].iter().position(|b| b.is_ascii_digit()) {
                let a = start + p;
                let e = a + d[a..].iter().take_while(|b| b.is_ascii_digit()).count();
                let num = NUMBERS[rng.below(NUMBERS.len())].as_bytes();
                d.splice(a..e, num.iter().copied());
            }
        }
        // truncate
        6 if len > 0 => d.truncate(rng.below(len)),
        // delete a range
        7 if len > 0 => {
            let a = rng.below(len);
            let e = (a + 1 + rng.below(64.min(len - a))).min(len);
            d.drain(a..e);
        }
        // insert random bytes
        8 => {
            let a = rng.below(len + 1);
            let k = 1 + rng.below(16);
            let bytes: Vec<u8> = (0..k).map(|_| rng.next_u64() as u8).collect();
            d.splice(a..a, bytes);
        }
        // duplicate a chunk several times (repeated opcodes, lines, entries)
        9 if len > 0 => {
            let a = rng.below(len);
            let e = (a + 1 + rng.below(32)).min(len);
            let chunk = d[a..e].to_vec();
            let times = 1 + rng.below(64);
            let at = rng.below(len + 1);
            let rep: Vec<u8> = chunk
                .iter()
                .copied()
                .cycle()
                .take(chunk.len() * times)
                .collect();
            d.splice(at..at, rep);
        }
        // splice: our head, the other's tail
        10 if !other.is_empty() => {
            let a = rng.below(len + 1);
            let b = rng.below(other.len());
            d.truncate(a);
            d.extend_from_slice(&other[b..]);
        }
        // insert a chunk of the other input
        11 if !other.is_empty() => {
            let b = rng.below(other.len());
            let e = (b + 1 + rng.below(64)).min(other.len());
            let at = rng.below(len + 1);
            d.splice(at..at, other[b..e].iter().copied());
        }
        _ => {
            if len > 0 {
                let i = rng.below(len);
                d[i] = d[i].wrapping_add(1);
            }
        }
    }
}
