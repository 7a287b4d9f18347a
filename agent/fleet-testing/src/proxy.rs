//! TCP proxies between a client and a real server: one that delays and counts the server's
//! bytes (a slow link), one that freezes the connections open at a moment (a lost reply).
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;
use std::time::Duration;

/// A TCP proxy that holds every byte from the server for `delay` before passing it on
/// (pipelined: a link with that latency, not one message at a time), and counts them.
pub struct DelayProxy {
    pub addr: String,
    /// Bytes the server sent through this proxy so far.
    pub from_server: Arc<AtomicU64>,
}

impl DelayProxy {
    pub fn start(rt: &tokio::runtime::Runtime, upstream: String, delay: Duration) -> Self {
        let listener = rt
            .block_on(tokio::net::TcpListener::bind("127.0.0.1:0"))
            .unwrap();
        let addr = listener.local_addr().unwrap().to_string();
        let from_server = Arc::new(AtomicU64::new(0));
        let counter = from_server.clone();
        rt.spawn(async move {
            use tokio::io::{AsyncReadExt, AsyncWriteExt};
            while let Ok((client, _)) = listener.accept().await {
                let Ok(server) = tokio::net::TcpStream::connect(&upstream).await else {
                    continue;
                };
                let _ = client.set_nodelay(true);
                let _ = server.set_nodelay(true);
                let (mut cr, mut cw) = client.into_split();
                let (mut sr, mut sw) = server.into_split();
                tokio::spawn(async move {
                    let _ = tokio::io::copy(&mut cr, &mut sw).await;
                });
                let (tx, mut rx) =
                    tokio::sync::mpsc::unbounded_channel::<(tokio::time::Instant, Vec<u8>)>();
                let counter = counter.clone();
                tokio::spawn(async move {
                    let mut buf = vec![0u8; 1 << 16];
                    loop {
                        let n = match sr.read(&mut buf).await {
                            Ok(0) | Err(_) => return,
                            Ok(n) => n,
                        };
                        counter.fetch_add(n as u64, Ordering::SeqCst);
                        let due = tokio::time::Instant::now() + delay;
                        if tx.send((due, buf[..n].to_vec())).is_err() {
                            return;
                        }
                    }
                });
                tokio::spawn(async move {
                    while let Some((due, bytes)) = rx.recv().await {
                        tokio::time::sleep_until(due).await;
                        if cw.write_all(&bytes).await.is_err() {
                            return;
                        }
                    }
                });
            }
        });
        DelayProxy { addr, from_server }
    }

    /// Bytes the server sent through this proxy so far.
    pub fn bytes(&self) -> u64 {
        self.from_server.load(Ordering::SeqCst)
    }
}

/// A TCP proxy whose `freeze` stalls every connection open at that moment (bytes are held,
/// nothing is closed: a reply lost in the network) while new connections work.
pub struct FreezeProxy {
    pub addr: String,
    /// Connections with an id below this are frozen.
    frozen_below: Arc<AtomicU64>,
    next_id: Arc<AtomicU64>,
}

impl FreezeProxy {
    pub fn start(rt: &tokio::runtime::Runtime, upstream: String) -> Self {
        let listener = rt
            .block_on(tokio::net::TcpListener::bind("127.0.0.1:0"))
            .unwrap();
        let addr = listener.local_addr().unwrap().to_string();
        let frozen_below = Arc::new(AtomicU64::new(0));
        let next_id = Arc::new(AtomicU64::new(0));
        let (fb, ids) = (frozen_below.clone(), next_id.clone());
        rt.spawn(async move {
            while let Ok((client, _)) = listener.accept().await {
                let id = ids.fetch_add(1, Ordering::SeqCst);
                let Ok(server) = tokio::net::TcpStream::connect(&upstream).await else {
                    continue;
                };
                let (cr, cw) = client.into_split();
                let (sr, sw) = server.into_split();
                for (mut r, mut w) in [
                    (
                        Box::new(cr) as Box<dyn tokio::io::AsyncRead + Send + Unpin>,
                        Box::new(sw) as Box<dyn tokio::io::AsyncWrite + Send + Unpin>,
                    ),
                    (Box::new(sr), Box::new(cw)),
                ] {
                    let fb = fb.clone();
                    tokio::spawn(async move {
                        use tokio::io::{AsyncReadExt, AsyncWriteExt};
                        let mut buf = vec![0u8; 1 << 16];
                        loop {
                            let n = match r.read(&mut buf).await {
                                Ok(0) | Err(_) => return,
                                Ok(n) => n,
                            };
                            if id < fb.load(Ordering::SeqCst) {
                                // Hold the connection open, forwarding nothing more.
                                tokio::time::sleep(Duration::from_secs(3600)).await;
                                return;
                            }
                            if w.write_all(&buf[..n]).await.is_err() {
                                return;
                            }
                        }
                    });
                }
            }
        });
        FreezeProxy {
            addr,
            frozen_below,
            next_id,
        }
    }

    /// Stalls every connection open now; later ones pass.
    pub fn freeze(&self) {
        let n = self.next_id.load(Ordering::SeqCst);
        self.frozen_below.store(n, Ordering::SeqCst);
    }
}
